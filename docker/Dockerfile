# Decision-support service image: Python 3.11 slim, CPU-only torch, non-root, migrate then serve.
# Build from the repository root:  docker build -f docker/Dockerfile -t resuscitation-dss .
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    RDSS_DATA_DIR=/data \
    RDSS_HOST=0.0.0.0 \
    RDSS_PORT=8000

WORKDIR /srv/rdss

# CPU-only torch from PyTorch's CPU wheel index first, so that installing the project below finds
# torch already satisfied instead of pulling the multi-gigabyte CUDA build from PyPI.
RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu

# The service finds alembic.ini, migrations/ and the shipped weights beside its source, so the
# project is installed in place (editable) rather than copied into site-packages.
COPY pyproject.toml README.md alembic.ini ./
COPY models ./models
COPY app ./app
COPY clients ./clients
COPY migrations ./migrations
COPY docker/prestart.sh /usr/local/bin/rdss-prestart
# server: the service; loadtest: what the compose file's loadtest profile runs in this image.
RUN pip install -e ".[server,loadtest]" \
    && chmod 0755 /usr/local/bin/rdss-prestart \
    && useradd --create-home --uid 10001 --shell /usr/sbin/nologin rdss \
    && mkdir -p /data \
    && chown rdss:rdss /data

USER rdss
# The SQLite database (sessions, readings, audit, fine-tuned model versions with their weights) and
# the bootstrap admin token live here.
VOLUME ["/data"]
EXPOSE 8000

HEALTHCHECK --interval=15s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]

ENTRYPOINT ["rdss-prestart"]
