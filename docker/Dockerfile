# matacq: one image for the API and the Dask workers (see docker/compose.yaml).
FROM python:3.11-slim-bookworm AS build
RUN apt-get update && apt-get install -y --no-install-recommends build-essential \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY pyproject.toml README.md ./
COPY service service
COPY storage storage
COPY acquisition acquisition
COPY fitting fitting
COPY web web
RUN python -m venv /opt/matacq && /opt/matacq/bin/pip install --no-cache-dir --upgrade pip \
    && /opt/matacq/bin/pip install --no-cache-dir .

FROM python:3.11-slim-bookworm
# The shared libraries the native modules need beyond the base image (Open3D: libEGL, libGL,
# libX11, libusb; numba: libgomp; ...): the same list scripts/setup.sh installs, checked
# against the venv by tests/unit/test_system_deps.py.
COPY scripts/system-packages.txt /tmp/system-packages.txt
RUN apt-get update \
    && sed -e 's/#.*//' /tmp/system-packages.txt | awk 'NF { print $1 }' \
       | xargs apt-get install -y --no-install-recommends \
    && rm -rf /var/lib/apt/lists/* /tmp/system-packages.txt \
    && useradd --create-home --uid 10001 matacq \
    && mkdir -p /data && chown matacq /data
COPY --from=build /opt/matacq /opt/matacq
ENV PATH=/opt/matacq/bin:$PATH MATACQ_DATA_DIR=/data MATACQ_HOST=0.0.0.0
# Fail the build, not the first job, when a native module cannot load its libraries.
RUN python -c "import open3d, pycolmap, cv2, OpenEXR, numba, psycopg, distributed, service.app"
USER matacq
WORKDIR /home/matacq
EXPOSE 8000
# No HEALTHCHECK here: the same image runs the API, the Dask scheduler and the workers, and
# only the API serves /healthz. docker/compose.yaml gives each service its own check; a single
# API container can take the API's: docker run --health-cmd 'python -c "import urllib.request;
# urllib.request.urlopen(\"http://127.0.0.1:8000/healthz\", timeout=5)"' ...
CMD ["matacq", "serve"]
