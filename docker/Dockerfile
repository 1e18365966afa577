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
# Open3D needs libusb at import time and OpenMP at run time.
RUN apt-get update && apt-get install -y --no-install-recommends libusb-1.0-0 libgomp1 \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --create-home --uid 10001 matacq \
    && mkdir -p /data && chown matacq /data
COPY --from=build /opt/matacq /opt/matacq
ENV PATH=/opt/matacq/bin:$PATH MATACQ_DATA_DIR=/data MATACQ_HOST=0.0.0.0
USER matacq
WORKDIR /home/matacq
EXPOSE 8000
HEALTHCHECK CMD python -c "import urllib.request,sys; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/healthz').status != 200)"
CMD ["matacq", "serve"]
