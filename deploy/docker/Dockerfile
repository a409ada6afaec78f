# rode: one image for the Ray head and workers, the clustering service and the trainer.
#
#   docker build -f deploy/docker/Dockerfile -t rode:latest .
#   docker build -f deploy/docker/Dockerfile --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu126 -t rode:cuda .
#
# CPU torch by default. The CUDA wheels bundle the CUDA runtime, so a CUDA image only needs another
# wheel index (TORCH_INDEX) and the host's driver via the NVIDIA container runtime; BASE_IMAGE
# swaps the base for one that already carries Python 3.11 (e.g. a CUDA/cuDNN image with it).
ARG BASE_IMAGE=python:3.11-slim-bookworm
FROM ${BASE_IMAGE}

ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ARG TORCH_VERSION=2.13.0
ARG UID=1000

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    TORCH_EXTENSIONS_DIR=/opt/rode/torch_extensions \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# curl for healthchecks against the Ray dashboard and the metrics endpoints; g++ builds the
# learner's fused GRU (rode/csrc) for the CPU it runs on.
RUN apt-get update \
    && apt-get install -y --no-install-recommends curl tini g++ \
    && rm -rf /var/lib/apt/lists/*

# Torch first and from its own index, so the CPU build is what pyproject's pin resolves to and
# this layer is cached across source edits.
RUN pip install --index-url "${TORCH_INDEX}" "torch==${TORCH_VERSION}"

WORKDIR /opt/rode
COPY pyproject.toml README.md ./
COPY rode ./rode
COPY services ./services
RUN pip install . \
    # The gRPC stubs are generated on first import; do it now, as root, into site-packages,
    # because the non-root user below cannot write there at run time.
    && python -c "import services.clustering.proto as p; p.pb2, p.pb2_grpc" \
    && rode --help > /dev/null \
    # The fused GRU for this build machine's CPU, where the non-root user finds it (a CPU
    # with other vector units builds its own there on first use).
    && python -c "from rode.fused_gru import extension; assert extension() is not None"

RUN useradd --create-home --uid "${UID}" --shell /usr/sbin/nologin rode \
    && mkdir -p /checkpoints /tmp/ray \
    && chown -R rode:rode /checkpoints /tmp/ray /opt/rode/torch_extensions
USER rode
WORKDIR /home/rode

# tini reaps Ray's many child processes and forwards SIGTERM, so `docker stop` drains cleanly.
ENTRYPOINT ["tini", "--", "rode"]
CMD ["--help"]
