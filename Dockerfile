# syntax=docker/dockerfile:1
# The DSPP humans service with the committed default bundle.
#   docker build -t dspp-humans .                     CPU build of torch on python:3.11-slim
#   deploy/build-image.sh                             the same with podman, no Docker or registry
#   docker build -t dspp-humans:cuda \
#     --build-arg BASE_IMAGE=nvidia/cuda:12.8.1-cudnn-runtime-ubuntu24.04 \
#     --build-arg TORCH_INDEX_URL=https://download.pytorch.org/whl/cu128 .
# Both stages start from BASE_IMAGE, so the virtual environment built in the first one finds the
# same interpreter in the second.
ARG BASE_IMAGE=python:3.11-slim-bookworm

FROM ${BASE_IMAGE} AS build
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
# CUDA base images have no Python of their own.
RUN command -v python3 >/dev/null || (apt-get update \
    && apt-get install -y --no-install-recommends python3 python3-venv \
    && rm -rf /var/lib/apt/lists/*)
# meshoptimizer (GLB levels of detail) comes as source only: the build stage compiles it, with
# g++ and the interpreter's headers (python:3.11-slim has them; a Debian python3 needs -dev).
RUN (command -v g++ >/dev/null && python3 -c "import sysconfig, os, sys; \
sys.exit(not os.path.exists(sysconfig.get_paths()['include'] + '/Python.h'))") \
    || (apt-get update && apt-get install -y --no-install-recommends g++ python3-dev \
    && rm -rf /var/lib/apt/lists/*)
RUN python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
# torch first, from its own index: PyPI's default wheel is the multi-GB CUDA build.
RUN pip install "torch==${TORCH_VERSION}" --index-url "${TORCH_INDEX_URL}"
WORKDIR /src
COPY pyproject.toml README.md LICENSE ./
COPY model ./model
COPY service ./service
RUN pip install .

FROM ${BASE_IMAGE} AS runtime
RUN command -v python3 >/dev/null || (apt-get update \
    && apt-get install -y --no-install-recommends python3 \
    && rm -rf /var/lib/apt/lists/*)
# A numeric USER lets Kubernetes check runAsNonRoot.
RUN groupadd --system --gid 10001 dspp \
    && useradd --system --uid 10001 --gid dspp --no-create-home --home-dir /app dspp
COPY --from=build /opt/venv /opt/venv
WORKDIR /app
COPY checkpoints/default ./checkpoints/default
# NUMBA_CACHE_DIR: model/kernels.py compiles on first use and caches where the service user can
# write (site-packages belongs to root).
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    DSPP_BUNDLE=/app/checkpoints/default \
    DSPP_HOST=0.0.0.0 \
    DSPP_PORT=8000 \
    DSPP_WORKERS=1 \
    NUMBA_CACHE_DIR=/tmp/numba-cache
USER 10001:10001
EXPOSE 8000
# The probe reads DSPP_PORT, so that a container started with another port (say, on the host's
# network) stays healthy.
HEALTHCHECK --interval=15s --timeout=3s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/healthz' % os.environ.get('DSPP_PORT', '8000'), timeout=2)"]
CMD ["python", "-m", "service"]
