# The service with a named volume for its database and fine-tuned weights, plus an opt-in load test:
#   docker compose -f docker/compose.yaml up -d
#   docker compose -f docker/compose.yaml --profile loadtest run --rm loadtest
services:
  api:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: resuscitation-dss:latest
    environment:
      RDSS_DATA_DIR: /data
      RDSS_LOG_LEVEL: ${RDSS_LOG_LEVEL:-info}
    ports:
      - "127.0.0.1:8000:8000"
    volumes:
      - rdss-data:/data
    restart: unless-stopped

  loadtest:
    image: resuscitation-dss:latest
    profiles: ["loadtest"]
    depends_on:
      api:
        condition: service_healthy
    # The load tester runs inside the API container's network namespace, so the service is on its
    # loopback interface: the load test refuses any non-loopback URL by design.
    network_mode: "service:api"
    # Sharing the PID namespace lets the load test read the server's CPU and memory.
    pid: "service:api"
    # The service writes its first admin token to the shared volume; the load test reads it there.
    volumes:
      - rdss-data:/data:ro
    entrypoint: ["python", "-m", "clients.loadtest"]
    command:
      - "--url=http://127.0.0.1:8000"
      - "--token-file=/data/admin-token"
      - "--patients=${LOADTEST_PATIENTS:-100}"
      - "--duration=${LOADTEST_DURATION_S:-120}"
      - "--transport=${LOADTEST_TRANSPORT:-http}"
      - "--json"

volumes:
  rdss-data:
