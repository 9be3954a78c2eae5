# bearloc: the service, the simulated robots and the client in one image.
# Build from the repository root:  docker build -f docker/Dockerfile -t bearloc .
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /app
COPY pyproject.toml README.md ./
COPY service ./service
COPY client ./client
COPY sim_robot ./sim_robot
# numba compiles service/core/chart_kernel.py once, here, into a cache the service user owns (numba only
# uses a cache folder it can write to); every container start then loads the kernels in milliseconds
ENV NUMBA_CACHE_DIR=/var/cache/bearloc-numba
RUN pip install . \
 && useradd --create-home --uid 10001 --shell /usr/sbin/nologin bearloc \
 && mkdir -p /data "$NUMBA_CACHE_DIR" \
 && python -c "import service.core.chart_kernel" \
 && chown -R bearloc:bearloc /data "$NUMBA_CACHE_DIR"

USER bearloc
# The database lives on a volume; REST listens on every interface of the container.
ENV BEARLOC_STORE__PATH=/data/bearloc.db \
    BEARLOC_API__HOST=0.0.0.0 \
    BEARLOC_API__PORT=8000
VOLUME ["/data"]
EXPOSE 8000 7447

HEALTHCHECK --interval=10s --timeout=3s --start-period=20s --retries=3 \
  CMD ["python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=2).status == 200 else 1)"]

CMD ["bearloc", "serve"]
