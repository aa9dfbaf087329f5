# `docker compose up --exit-code-from controller`: the SITL for users with Docker.
#   plant       PX4-like autopilot emulator flying the simulated hexarotor (lockstep clock)
#   controller  the core's QP controller over MAVLink; writes log, metrics, plots to ./out/compose
#   mavproxy    (profile "gcs": `docker compose --profile gcs up`) routes the plant's GCS link to
#               a ground station: TCP 127.0.0.1:5760 and UDP to THEX_GCS_OUT
# Configuration through the environment (or an .env file next to this one):
#   THEX_TASK, THEX_LEVEL, THEX_SEED, THEX_NOISE, THEX_DURATION, THEX_CLOCK, THEX_FT
#   THEX_BIND (plant bind address), THEX_PLANT_HOST, THEX_API_PORT, THEX_GCS_PORT, THEX_GCS_OUT,
#   THEX_GCS_TCP_PORT, THEX_OUT
name: thex-sitl

x-thex: &thex
  build:
    context: .
  image: thex-sitl:latest
  init: true

services:
  plant:
    <<: *thex
    command: ["thex-sitl", "plant"]
    environment:
      THEX_LINK: "udp:${THEX_BIND:-0.0.0.0}:${THEX_API_PORT:-14580},udp:${THEX_BIND:-0.0.0.0}:${THEX_GCS_PORT:-18570}"
      THEX_CLOCK: "${THEX_CLOCK:-lockstep}"
      THEX_FT: "${THEX_FT:-mavlink}"
      THEX_TASK: "${THEX_TASK:-push-and-slide}"
      THEX_LEVEL: "${THEX_LEVEL:-jerk}"
      THEX_SEED: "${THEX_SEED:-0}"
      THEX_NOISE: "${THEX_NOISE:-none}"
      THEX_EXIT_AFTER_FLIGHT: "1"
    expose:
      - "14580/udp"
      - "18570/udp"

  controller:
    <<: *thex
    command: ["thex-sitl", "controller"]
    environment:
      THEX_CONNECT: "udpout:${THEX_PLANT_HOST:-plant}:${THEX_API_PORT:-14580}"
      THEX_FT: "${THEX_FT:-mavlink}"
      THEX_TASK: "${THEX_TASK:-push-and-slide}"
      THEX_LEVEL: "${THEX_LEVEL:-jerk}"
      THEX_SEED: "${THEX_SEED:-0}"
      THEX_NOISE: "${THEX_NOISE:-none}"
      THEX_DURATION: "${THEX_DURATION:-}"
      THEX_OUT: "${THEX_OUT:-/out}"
    volumes:
      - "./out/compose:/out"
    depends_on:
      - plant

  mavproxy:
    <<: *thex
    profiles: ["gcs"]
    command:
      - "mavproxy.py"
      - "--master=udpout:${THEX_PLANT_HOST:-plant}:${THEX_GCS_PORT:-18570}"
      - "--out=tcpin:${THEX_BIND:-0.0.0.0}:${THEX_GCS_TCP_PORT:-5760}"
      - "--out=${THEX_GCS_OUT:-udpout:host.docker.internal:14550}"
      - "--non-interactive"
      - "--daemon"
      - "--state-basedir=${THEX_OUT:-/out}"
      - "--logfile=${THEX_OUT:-/out}/mavproxy.tlog"
    extra_hosts:
      - "host.docker.internal:host-gateway"
    ports:
      - "127.0.0.1:5760:5760/tcp"
    volumes:
      - "./out/compose:/out"
    depends_on:
      - plant
