# trajgen planning service: REST on 8000, gRPC on 50051, bundled model included (docs/deploy.md).
#
#   docker build -t trajgen:0.1.0 .                                     # CPU build of jax
#   docker build --build-arg JAX_EXTRA=cuda12 -t trajgen:0.1.0-cuda12 .  # CUDA 12 build of jax
#
# The CUDA build needs no CUDA base image: jax[cuda12] brings the CUDA runtime, cuDNN, cuBLAS,
# ... as pip wheels; the host only needs the NVIDIA driver and the NVIDIA container toolkit.

ARG PYTHON_VERSION=3.11

# ---- build: resolve and install the package and its dependencies into /opt/venv -------------
FROM python:${PYTHON_VERSION}-slim-bookworm AS build

# "" = the CPU build of jax; "cuda12" (or "cuda13", where jax publishes it) = jax[<extra>].
ARG JAX_EXTRA=""

ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1

# g++ builds the native CPU kernels (setup.py, trajgen/native/kernels.cc) and, with the gcc it
# brings, the batcher that mypyc compiles (trajgen/engine/batcher.py); only this stage has them.
RUN apt-get update \
 && apt-get install -y --no-install-recommends g++=4:12.2.0-3 \
 && rm -rf /var/lib/apt/lists/*

RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH

WORKDIR /src
# Only what the wheel is built from (.dockerignore allows no more): the package, with the bundled
# model as package data (service/trajgen/models/default), and its metadata.
COPY pyproject.toml setup.py README.md ./
COPY service/ ./service/

# One resolve for the package and, when asked for, the CUDA build of jax within the project's
# own jax range (so the CUDA plugin matches the jaxlib that is installed).
RUN if [ -n "${JAX_EXTRA}" ]; then \
        pip install --no-cache-dir . "jax[${JAX_EXTRA}]>=0.7,<0.13"; \
    else \
        pip install --no-cache-dir .; \
    fi \
 && python -c "import importlib.resources as r; m = r.files('trajgen') / 'models' / 'default'; assert (m / 'model.json').is_file() and (m / 'weights.safetensors').is_file(), m" \
 && python -c "import trajgen.native as n; assert n.available(), n.unavailable_reason()" \
 && python -c "import trajgen.engine as e; assert e.COMPILED['batcher'], e.COMPILED" \
 && trajgen --version

# ---- runtime: the venv only, as a non-root user ------------------------------------------------
FROM python:${PYTHON_VERSION}-slim-bookworm AS runtime

ARG JAX_EXTRA=""
LABEL org.opencontainers.image.title="trajgen" \
      org.opencontainers.image.description="Cubic-spiral trajectory planning service (REST 8000, gRPC 50051)" \
      org.opencontainers.image.licenses="Apache-2.0" \
      io.trajgen.jax-extra="${JAX_EXTRA}"

# /data: the working directory, owned by the user so that a named volume mounted there (a LUT
# build, say) starts out writable.
RUN groupadd --system --gid 10001 trajgen \
 && useradd --system --no-log-init --uid 10001 --gid trajgen --no-create-home \
        --home-dir /nonexistent --shell /usr/sbin/nologin trajgen \
 && install -d -o 10001 -g 10001 /data

COPY --from=build /opt/venv /opt/venv

# MPLCONFIGDIR: matplotlib (imported by the offline tools) needs a writable config dir, and /tmp
# is the one writable path when the root filesystem is mounted read-only (compose, k8s).
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    MPLCONFIGDIR=/tmp/matplotlib \
    TRAJGEN_HOST=0.0.0.0 \
    TRAJGEN_HTTP__PORT=8000 \
    TRAJGEN_GRPC__PORT=50051

WORKDIR /data
USER 10001:10001

EXPOSE 8000 50051

# The slim image has no curl: the check is Python's urllib (exit 1 on 503 while warming or
# draining, or when the port does not answer). The port follows TRAJGEN_HTTP__PORT (set that,
# not --http-port, to move the REST port).
HEALTHCHECK --interval=10s --timeout=5s --start-period=180s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/readyz' % os.environ.get('TRAJGEN_HTTP__PORT', '8000'), timeout=4)"]

# SIGTERM (docker stop, k8s) makes readiness 503 and drains for TRAJGEN_DRAIN_GRACE_S, then
# exits 0: give the container a stop timeout above that (compose stop_grace_period, k8s
# terminationGracePeriodSeconds).
STOPSIGNAL SIGTERM
ENTRYPOINT ["trajgen"]
CMD ["serve"]
