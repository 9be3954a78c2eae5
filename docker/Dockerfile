# bearloc: the service, the simulated robots and the client in one image.
# Build from the repository root:  docker build -f docker/Dockerfile -t bearloc .   (or: make image)
#
# BASE_IMAGE: any Debian-like image with Python 3.11, `python3 -m venv` and `useradd`; python:3.11-slim by
#   default, a debootstrap'd bookworm with python3 + python3-venv in tests/e2e/test_compose_docker.py.
# WHEELHOUSE: empty (default) installs from PyPI. Set to a folder of the build context that holds wheels of
#   every dependency plus setuptools (`make image-offline` builds one with `pip wheel` and sends it in as
#   `wheelhouse/`): the install then runs with `--no-index`, without network.
ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}
ARG WHEELHOUSE=

# Everything is installed into a venv (VIRTUAL_ENV, first on PATH), so that the same steps work on
# python:3.11-slim (its own pip) and on a plain Debian base (python3-venv, no system pip).
# The database lives on a volume; REST listens on every interface of the container.
# (Few steps after the install: each step of the classic builder copies the whole tree on the vfs driver.)
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    VIRTUAL_ENV=/opt/bearloc \
    PATH=/opt/bearloc/bin:$PATH \
    BEARLOC_STORE__PATH=/data/bearloc.db \
    BEARLOC_API__HOST=0.0.0.0 \
    BEARLOC_API__PORT=8000

WORKDIR /app
# Without WHEELHOUSE this copies pyproject.toml a second time, into /wheels, where nothing reads it.
COPY ${WHEELHOUSE:-pyproject.toml} /wheels/
COPY pyproject.toml README.md ./
COPY service ./service
COPY client ./client
COPY sim_robot ./sim_robot
# numba compiles service/core/chart_kernel.py once, here, into a cache the service user owns (numba only
# uses a cache folder it can write to); every container start then loads the kernels in milliseconds
ENV NUMBA_CACHE_DIR=/var/cache/bearloc-numba
RUN python3 -m venv "$VIRTUAL_ENV" \
 && if [ -n "$WHEELHOUSE" ]; then pip install --no-index --find-links /wheels .; else pip install .; fi \
 && rm -rf /wheels \
 && useradd --create-home --uid 10001 --shell /usr/sbin/nologin bearloc \
 && mkdir -p /data "$NUMBA_CACHE_DIR" \
 && python -c "import service.core.chart_kernel" \
 && chown -R bearloc:bearloc /data "$NUMBA_CACHE_DIR"

USER bearloc
VOLUME ["/data"]
EXPOSE 8000 7447

# No HEALTHCHECK here: every container of this image would inherit it, and only the `bearloc serve` one
# answers /healthz (robots and the trainer would read unhealthy). docker/compose.yaml gives the service its
# check; with plain `docker run` add --health-cmd (docs/docker.md).
CMD ["bearloc", "serve"]
