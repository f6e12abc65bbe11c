# The registry, coral-pull and coral-eval in one image.
# CPU torch by default; pass --build-arg TORCH_SPEC=... (and PIP_EXTRA_INDEX_URL) for another build.
FROM python:3.11-slim AS base

ARG TORCH_SPEC="torch==2.13.0"
ARG PIP_EXTRA_INDEX_URL=""
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 \
    CORAL_DATA_DIR=/data CORAL_HOST=0.0.0.0 CORAL_PORT=8000 HF_HUB_OFFLINE=1 MUJOCO_GL=egl

RUN apt-get update && apt-get install -y --no-install-recommends libegl1 libgl1 curl \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --create-home --uid 10001 coral && mkdir -p /data && chown coral /data

WORKDIR /app
# torch first and pinned: an unpinned requirement would pull a multi-GB CUDA build.
RUN pip install ${PIP_EXTRA_INDEX_URL:+--extra-index-url "$PIP_EXTRA_INDEX_URL"} "$TORCH_SPEC"
COPY pyproject.toml README.md ./
COPY registry registry
COPY manager manager
COPY sim_eval sim_eval
COPY migrations migrations
# ray: coral-eval run --ray (the eval-worker), and this image as a Ray node (`ray start --address HEAD:6379 --block`).
RUN pip install ".[registry,robot,s3,sim,ray]"

USER coral
VOLUME ["/data"]
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s --retries=5 CMD curl -fsS http://127.0.0.1:8000/healthz || exit 1
CMD ["coral", "serve"]
