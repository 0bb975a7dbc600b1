# replica: teleoperation server, production image.
#
#   docker build -f docker/Dockerfile -t replica .          (from the repository root)
#   docker run -e REPLICA_API_TOKEN=... -p 8000:8000 -v replica-data:/data replica
#   (the UI is at /ui/ on 8000; Viser's own port stays on the container's loopback)
#
# BASE must provide `python3` (>= 3.11, with the venv module) and apt-get (Debian/Ubuntu).
# Every stage uses the same BASE so the virtualenv's interpreter link stays valid.
ARG BASE=python:3.11-slim-bookworm

# --- deps: a virtualenv in /opt/replica with every dependency ------------------------------
FROM ${BASE} AS deps
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1
RUN python3 -m venv /opt/replica
WORKDIR /src
COPY pyproject.toml ./
# Keyed on pyproject.toml only: a code change reuses this layer (~1 GB of wheels).
RUN python3 -c "import tomllib; d = tomllib.load(open('pyproject.toml', 'rb')); print('\n'.join(d['project']['dependencies']))" > /tmp/requirements.txt \
 && /opt/replica/bin/pip install -r /tmp/requirements.txt

# --- build: replica itself as a wheel ---------------------------------------------------------
FROM deps AS build
COPY README.md ./
COPY mapping ./mapping
COPY server ./server
COPY sim ./sim
COPY web ./web
RUN /opt/replica/bin/pip wheel --no-deps --wheel-dir /wheels .

# --- runtime: the venv, offscreen GL for MuJoCo, a non-root user ---------------------------
FROM ${BASE} AS runtime
ARG DEBIAN_FRONTEND=noninteractive
LABEL org.opencontainers.image.title="replica" \
      org.opencontainers.image.description="Teleoperation server for real-time motion replication" \
      org.opencontainers.image.licenses="MIT"
# EGL (default) and OSMesa software rendering for MuJoCo's offscreen cameras (no GPU needed).
RUN apt-get update \
 && apt-get install -y --no-install-recommends \
        libegl1 libegl-mesa0 libgl1-mesa-dri libgles2 libglx-mesa0 libosmesa6 \
 && rm -rf /var/lib/apt/lists/*
RUN groupadd --system --gid 10001 replica \
 && useradd --system --uid 10001 --gid replica --home-dir /home/replica --create-home \
        --shell /usr/sbin/nologin replica \
 && install -d -o replica -g replica -m 0750 /data
COPY --from=deps /opt/replica /opt/replica
COPY --from=build /wheels /tmp/wheels
RUN /opt/replica/bin/pip install --no-deps --no-index --no-cache-dir /tmp/wheels/*.whl \
 && rm -rf /tmp/wheels \
 && /opt/replica/bin/replica --help > /dev/null
COPY docker/entrypoint.py /usr/local/bin/replica-entrypoint
COPY docker/healthcheck.py /usr/local/bin/replica-healthcheck
RUN chmod 0755 /usr/local/bin/replica-entrypoint /usr/local/bin/replica-healthcheck

# Every setting is a REPLICA_ variable (see server/settings.py); these are the container's
# defaults. Binding 0.0.0.0 is refused by the entrypoint unless REPLICA_API_TOKEN is set.
ENV PATH=/opt/replica/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    REPLICA_HOST=0.0.0.0 \
    REPLICA_PORT=8000 \
    REPLICA_UI_PORT=8080 \
    REPLICA_DATA_DIR=/data \
    MUJOCO_GL=egl \
    PYOPENGL_PLATFORM=egl \
    NUMBA_CACHE_DIR=/tmp/numba-cache \
    MPLCONFIGDIR=/tmp/matplotlib

USER replica
WORKDIR /home/replica
VOLUME ["/data"]
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD ["/usr/local/bin/replica-healthcheck"]
ENTRYPOINT ["/usr/local/bin/replica-entrypoint"]
CMD ["replica", "serve"]
