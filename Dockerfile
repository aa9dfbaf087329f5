# thex-sitl: one image for the plant, the controller and (profile "gcs") MAVProxy.
# Built by `docker compose up` (the plant service builds it, the other services reuse it); needs
# no registry but PyPI at build time. Works with BuildKit and with the classic builder.

# --- build: every runtime dependency, then the project's wheel, into a virtual environment ----
FROM python:3.11-slim AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
RUN python3 -m venv /opt/thex-sitl/venv
ENV PATH=/opt/thex-sitl/venv/bin:$PATH
# the dependencies first, from pyproject.toml alone: a source change does not reinstall them
COPY pyproject.toml ./
RUN python3 -c "import tomllib; p = tomllib.load(open('pyproject.toml', 'rb'))['project']; \
x = p['optional-dependencies']; print('\n'.join(p['dependencies'] + x['mavlink'] + x['zenoh']))" \
        > /tmp/requirements.txt \
    && pip install -r /tmp/requirements.txt \
    # MAVProxy for the gcs profile, headless: without its 3-D map and GUI dependencies (vtk,
    # opencv, quantized-mesh-tile: ~1 GB), which the router (--non-interactive) never imports
    && pip install --no-deps "MAVProxy>=1.8" \
    && pip install defusedxml pynmeagps \
    # and without its Cesium web app (116 MB; the module needs the `cesium` extra, not installed)
    && find /opt/thex-sitl/venv -type d -name mavproxy_cesium -prune -exec rm -r {} +
COPY README.md ./
COPY thex_sitl thex_sitl
COPY bridge bridge
COPY sitl_models sitl_models
RUN pip wheel --no-deps --wheel-dir /tmp/wheels . \
    && pip install --no-deps /tmp/wheels/thex_sitl-*.whl

# --- runtime: the virtual environment only (no source copy, no build/, no egg-info) ----------
FROM python:3.11-slim
ENV PATH=/opt/thex-sitl/venv/bin:$PATH \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    MPLBACKEND=Agg \
    MPLCONFIGDIR=/tmp/matplotlib \
    NUMBA_CACHE_DIR=/opt/thex-sitl/numba-cache \
    THEX_SITL_CACHE=/opt/thex-sitl/cache
COPY --from=build /opt/thex-sitl/venv /opt/thex-sitl/venv
# Compile every numba kernel and generate the MAVLink dialect now, at build time, so a container
# starts in about a second. numba keys its cache on the source files' path and mtime, which the
# image fixes; the cache folders are writable by any uid (numba refuses a read-only cache folder
# and would compile again), so the kernels load whoever the container runs as. (No chmod -R of
# the venv: it would copy every file into this layer.)
RUN PYTHONDONTWRITEBYTECODE= python3 -c "import bridge.mavlink.dialect as d, thex_sitl.warmup as w; \
d.load(); print(f'thex-sitl: numba kernels compiled in {w.warm_up():.0f} s')" \
    && find /opt/thex-sitl/numba-cache /opt/thex-sitl/cache -type d -exec chmod 1777 {} + \
    && find /opt/thex-sitl/numba-cache /opt/thex-sitl/cache -type f -exec chmod a+r {} + \
    && useradd --uid 1000 --no-create-home --home-dir /tmp thex \
    && mkdir -m 1777 /work
# a working directory any uid can write (`docker run --rm thex-sitl:latest thex-sitl demo`
# writes out/demo there; compose services write to the /out mount)
WORKDIR /work

# PX4's conventional UDP ports: API link 14580 -> 14540, GCS link 18570 -> 14550; MAVProxy TCP
EXPOSE 14540/udp 14550/udp 14580/udp 18570/udp 5760/tcp
# Starts as root only to hand ./out to the checkout's owner, then drops to that user (or to
# `thex`, uid 1000, without the compose mounts): bridge/entrypoint.py
ENTRYPOINT ["python3", "-m", "bridge.entrypoint"]
CMD ["thex-sitl", "--help"]
