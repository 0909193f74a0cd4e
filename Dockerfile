# The mollsvc image: `mollsvc serve` by default, `mollsvc worker` for job workers
# (docker-compose.yml runs both). Build: docker build -t mollsvc .
FROM python:3.11-slim

# rasterio's bundled GDAL links the system libexpat, which python:*-slim no longer ships
# (docker-library/python#984). Every other native library (GDAL, PROJ, OpenCV headless,
# libpq, zenoh) comes inside the wheels, so no GDAL, libGL or libglib from apt.
RUN apt-get update \
    && apt-get install -y --no-install-recommends libexpat1 \
    && rm -rf /var/lib/apt/lists/*

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /src
# Dependencies first, from pyproject.toml alone, so a code change reuses this layer.
COPY pyproject.toml README.md ./
RUN pip install . && pip uninstall -y mollsvc
COPY mollsvc mollsvc
COPY tiles tiles
COPY api api
COPY workers workers
RUN pip install --no-deps . && rm -rf /src

# An empty named volume mounted on /data takes this directory's owner.
RUN useradd --create-home --uid 10001 --user-group mollsvc \
    && mkdir /data \
    && chown mollsvc:mollsvc /data
USER mollsvc
WORKDIR /data
VOLUME /data

# Without MOLLSVC_TOKENS the server refuses 0.0.0.0 and says so: tokens are required.
# numba caches compiled planner kernels beside the source, which this user cannot write
ENV MOLLSVC_DATA_DIR=/data \
    NUMBA_CACHE_DIR=/tmp/numba-cache \
    MOLLSVC_HOST=0.0.0.0 \
    MOLLSVC_PORT=8000
EXPOSE 8000
CMD ["mollsvc", "serve"]
