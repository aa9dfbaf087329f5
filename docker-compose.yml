# `docker compose up`: the SITL for users with Docker; it ends after the flight. The flight's
# verdict is the controller's exit code: `docker compose ps -a controller --format
# '{{.ExitCode}}'` (or, without the gcs profile, `docker compose up --exit-code-from controller`,
# which also stops the stack when any service ends: not with MAVProxy).
#   plant       PX4-like autopilot emulator flying the simulated hexarotor (lockstep clock); it
#               builds the image the other services reuse (one build per `up`, no pull); it
#               exits after the flight (the controller's disarm)
#   controller  the core's QP controller over MAVLink (in the plant's network namespace: the
#               link is loopback); writes log, metrics, plots to ./out/compose; exits 0 after a
#               good flight
#   mavproxy    (profile "gcs": `docker compose --profile gcs up`) routes the plant's GCS link
#               to a ground station: TCP 127.0.0.1:5760 and UDP to THEX_GCS_OUT; records
#               ./out/compose/mavproxy.tlog; restarted if it fails, ends when the plant has
#               (bridge/entrypoint.py, THEX_FOLLOW): its own end cannot end the flight
# Files in ./out belong to the owner of this file's checkout (bridge/entrypoint.py), or to
# THEX_UID:THEX_GID when set.
# Configuration through the environment (or an .env file next to this one):
#   THEX_TASK, THEX_LEVEL, THEX_SEED, THEX_NOISE, THEX_DURATION, THEX_CLOCK, THEX_FT
#   THEX_API_BIND, THEX_BIND (the plant's API and GCS link bind addresses), THEX_PLANT_HOST
#   (the plant's address for the controller, default 127.0.0.1, and MAVProxy, default "plant"),
#   THEX_API_PORT, THEX_GCS_PORT, THEX_GCS_OUT, THEX_GCS_TCP_PORT, THEX_OUT, THEX_UID, THEX_GID,
#   THEX_EXIT_AFTER_FLIGHT, THEX_CPU (plant and controller: auto = one shared CPU, none, or N)
name: thex-sitl

x-thex: &thex
  image: thex-sitl:latest
  pull_policy: never  # a local image: the plant service builds it
  init: true

# the results folder and the reference whose owner the files get
x-out: &out
  - "./out:/out"
  - "./docker-compose.yml:/etc/thex-sitl/owner-ref:ro"

services:
  plant:
    <<: *thex
    build:
      context: .
    pull_policy: build  # build (from the layer cache when nothing changed), never pull
    command: ["thex-sitl", "plant"]
    environment:
      # API link on loopback (the controller shares this network namespace); GCS link on the
      # compose network for MAVProxy
      THEX_LINK: "udp:${THEX_API_BIND:-127.0.0.1}:${THEX_API_PORT:-14580},udp:${THEX_BIND:-0.0.0.0}:${THEX_GCS_PORT:-18570}"
      THEX_CLOCK: "${THEX_CLOCK:-lockstep}"
      THEX_FT: "${THEX_FT:-mavlink}"
      THEX_TASK: "${THEX_TASK:-push-and-slide}"
      THEX_LEVEL: "${THEX_LEVEL:-jerk}"
      THEX_SEED: "${THEX_SEED:-0}"
      THEX_NOISE: "${THEX_NOISE:-none}"
      # the plant exits after the flight (the controller's disarm), so a plain `up` ends; the
      # controller writes its results after that, on its own (no service stops it)
      THEX_EXIT_AFTER_FLIGHT: "${THEX_EXIT_AFTER_FLIGHT:-1}"
      # plant and controller on one CPU (the highest each may use: the same one unless
      # THEX_CPU names another): the lockstep halves take turns (bridge/cpu.py); with
      # THEX_CLOCK=realtime set THEX_CPU=none
      THEX_CPU: "${THEX_CPU:-auto}"
    expose:
      - "14580/udp"
      - "18570/udp"

  controller:
    <<: *thex
    command: ["thex-sitl", "controller"]
    # the plant's network namespace: the lockstep link runs over loopback, ~3x faster than
    # across the compose bridge network (README, Docker)
    network_mode: "service:plant"
    environment:
      THEX_CONNECT: "udpout:${THEX_PLANT_HOST:-127.0.0.1}:${THEX_API_PORT:-14580}"
      THEX_FT: "${THEX_FT:-mavlink}"
      THEX_TASK: "${THEX_TASK:-push-and-slide}"
      THEX_LEVEL: "${THEX_LEVEL:-jerk}"
      THEX_SEED: "${THEX_SEED:-0}"
      THEX_NOISE: "${THEX_NOISE:-none}"
      THEX_DURATION: "${THEX_DURATION:-}"
      THEX_CPU: "${THEX_CPU:-auto}"
      THEX_OUT: "${THEX_OUT:-/out/compose}"
      THEX_UID: "${THEX_UID:-}"
      THEX_GID: "${THEX_GID:-}"
      THEX_OWNER_REF: "/etc/thex-sitl/owner-ref"
    volumes: *out
    depends_on:
      - plant
    stop_grace_period: 30s  # stopped early (the plant failed): still writes what it has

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
      - "--state-basedir=${THEX_OUT:-/out/compose}"
      - "--logfile=${THEX_OUT:-/out/compose}/mavproxy.tlog"
    extra_hosts:
      - "host.docker.internal:host-gateway"
    ports:
      - "127.0.0.1:${THEX_GCS_TCP_PORT:-5760}:${THEX_GCS_TCP_PORT:-5760}/tcp"
    environment:
      THEX_OUT: "${THEX_OUT:-/out/compose}"
      THEX_UID: "${THEX_UID:-}"
      THEX_GID: "${THEX_GID:-}"
      THEX_OWNER_REF: "/etc/thex-sitl/owner-ref"
      # ends (exit 0) once the plant's service name has stopped resolving: after the flight
      THEX_FOLLOW: "${THEX_PLANT_HOST:-plant}"
    volumes: *out
    restart: on-failure  # a crashed or killed router comes back; the flight goes on
    depends_on:
      - plant
