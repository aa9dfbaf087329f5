# thex-sitl: the plant (PX4-like autopilot emulator) and the controller, one image for both.
# Built by `docker compose build`; no registry but PyPI is needed at build time.
FROM python:3.11-slim

ARG WITH_MAVPROXY=1
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    MPLBACKEND=Agg \
    THEX_SITL_CACHE=/opt/thex-sitl/cache

WORKDIR /opt/thex-sitl
COPY pyproject.toml README.md ./
COPY thex_sitl thex_sitl
COPY bridge bridge
COPY sitl_models sitl_models

# the MAVLink dialect module is generated here, at build time, from bridge/thex.xml
RUN pip install --no-cache-dir ".[mavlink,zenoh]" \
    && if [ "$WITH_MAVPROXY" = "1" ]; then pip install --no-cache-dir MAVProxy; fi \
    && python -c "import bridge.dialect as d; d.load()" \
    && useradd --create-home --uid 1000 thex \
    && mkdir -p /out && chown -R thex /out /opt/thex-sitl/cache

USER thex
# PX4's conventional UDP ports: API link 14580 -> 14540, GCS link 18570 -> 14550; MAVProxy TCP
EXPOSE 14540/udp 14550/udp 14580/udp 18570/udp 5760/tcp
CMD ["thex-sitl", "--help"]
