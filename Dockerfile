# One image for every swarm service (plant, agents, ground station, recorder; with
# docker-compose.local-router.yml also the router). A standard Dockerfile: Docker users build it
# from the official python image with network access; `make compose-test` builds it offline
# from wheels made on the host (scripts/compose_test.py) on a locally made base image.
FROM python:3.11-slim

# A venv: the same layout whether the base image's Python is pip-managed (the official image)
# or Debian's externally managed python3 (the debootstrap base made here).
RUN python3 -m venv /opt/swarm
ENV PATH=/opt/swarm/bin:$PATH PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /app

# Dependencies first, in their own layer: it changes only when the wheels do. wheelhouse/ holds
# the dependency wheels the host built (pip wheel, pinned to the host's tested venv) and is empty
# in a plain clone, where this step is skipped and the next one installs from the index.
COPY wheelhouse/ ./wheelhouse/
RUN if ls wheelhouse/*.whl > /dev/null 2>&1; then \
        pip install --no-index --find-links wheelhouse wheelhouse/*.whl; \
    fi

COPY pyproject.toml README.md ./
COPY swarm ./swarm
COPY agent_proc ./agent_proc
COPY ground_station ./ground_station
COPY sitl_plant ./sitl_plant
COPY bench ./bench
COPY scenarios ./scenarios
# With the wheelhouse: no network at all (build backend and dependencies are already there).
RUN if ls wheelhouse/*.whl > /dev/null 2>&1; then \
        pip install --no-index --find-links wheelhouse --no-build-isolation . ; \
    else \
        pip install . ; \
    fi && rm -rf wheelhouse build

# Waits for $SWARM_WAIT_FOR (the router) before exec'ing the service's command, which then runs
# as PID 1 and handles SIGTERM itself (every swarm executable does), so `down` is quick.
COPY scripts/container_entrypoint.py /usr/local/bin/swarm-entrypoint
ENTRYPOINT ["python", "/usr/local/bin/swarm-entrypoint"]
# scripts/compose_test.py prunes the dangling images a rebuild leaves, by this label only.
LABEL io.github.swarm-scaling.image="swarm-scaling"
