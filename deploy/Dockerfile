# syntax=docker/dockerfile:1
# BREATH-VL navigator: ONE image for every Python process of the stack (gateway,
# perception, registration, vlm, worker), the `breathvl` CLI and `breathvl-client`.
# docker-compose.yml picks the process with `command:`, e.g.
#   python -m services.gateway | services.perception | ... | services.worker
# and probes it with `python -m services.common.healthcheck PORT` (or --rq-worker).
#
# Stages:
#   builder  wheels of the wire package (protos/python: breathvl-wire, the committed
#            gRPC stubs and their conversions), the library (breathvl + services) with
#            its `services` extra (what services/ needs beyond the library), the client
#            (depending on breathvl-wire by name) and every pinned dependency;
#   runtime  python:3.11-slim-bookworm + Mesa's offscreen OpenGL (EGL, OSMesa), the
#            wheels installed offline, no compiler, a non-root user (uid 10001).
#
# Build args:
#   ONNX_GPU=1  replace onnxruntime by onnxruntime-gpu (CUDA 12 + cuDNN from PyPI) for
#               the `gpu` compose profile (image breathvl:0.1.0-gpu).
#   VLM=1       add the `vlm` extra (torch CPU, transformers and its `serve` engine) for
#               the `vlm-cpu` compose profile and the cpu-vlm Kubernetes overlay (image
#               breathvl-vlm:0.1.0): `breathvl vlm serve` on the shipped model.
ARG PYTHON_IMAGE=python:3.11-slim-bookworm

FROM ${PYTHON_IMAGE} AS builder
ARG VLM=0
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
COPY pyproject.toml README.md ./
COPY breathvl ./breathvl
COPY services ./services
COPY protos/python ./protos/python
COPY clients/python ./clients/python
# the wire package and the library with their pinned dependencies and the services
# extra (breathvl-wire, on no index, from its folder); the client and pyrender
# without theirs (pyrender pins a PyOpenGL that breaks OSMesa; its other
# dependencies are pinned in pyproject.toml, as `make setup` does). The client's
# wheel names breathvl-wire==0.1.0, not this image's folder (clients/python/setup.py).
# With VLM=1 also the vlm extra, torch from PyTorch's CPU index (PyPI's wheel bundles CUDA).
RUN extras="services"; if [ "$VLM" = "1" ]; then extras="services,vlm"; fi \
 && pip wheel --wheel-dir /wheels --extra-index-url https://download.pytorch.org/whl/cpu \
        ./protos/python ".[$extras]" \
 && BREATHVL_WIRE_REQUIREMENT=breathvl-wire==0.1.0 \
    pip wheel --wheel-dir /wheels --no-deps ./clients/python "pyrender==0.1.45"


FROM ${PYTHON_IMAGE} AS runtime
ARG ONNX_GPU=0
ARG VLM=0
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN apt-get update \
 && apt-get install -y --no-install-recommends \
        libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6 libgomp1 \
 && rm -rf /var/lib/apt/lists/*
COPY --from=builder /wheels /tmp/wheels
RUN extras="services"; if [ "$VLM" = "1" ]; then extras="services,vlm"; fi \
 && pip install --no-index --find-links /tmp/wheels "breathvl[$extras]" breathvl-client \
 && pip install --no-index --no-deps --find-links /tmp/wheels pyrender \
 && if [ "$ONNX_GPU" = "1" ]; then \
        pip uninstall -y onnxruntime \
        && pip install "onnxruntime-gpu[cuda,cudnn]==1.23.2"; \
    fi \
 && rm -rf /tmp/wheels

RUN groupadd --gid 10001 breathvl \
 && useradd --uid 10001 --gid 10001 --create-home --shell /usr/sbin/nologin breathvl \
 && mkdir -p /data \
 && chown breathvl:breathvl /data

# services listen on every interface inside the container (compose networks decide
# who reaches them); logs are JSON lines on stderr; job files under /data.
ENV PYOPENGL_PLATFORM=egl \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    MPLCONFIGDIR=/tmp/matplotlib \
    BREATHVL_BIND=0.0.0.0 \
    BREATHVL_DATA_DIR=/data
WORKDIR /home/breathvl
USER 10001:10001
EXPOSE 50051 8080 50052 50053 50054 8000
# health checks are per service, in docker-compose.yml
CMD ["python", "-m", "services.gateway"]
