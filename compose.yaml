# docker compose up -d    (reads CBC_TRANSFER_API_TOKEN from the shell or .env)
#
# tests/deploy_consistency.rs keeps this file in agreement with the Dockerfile
# and the binary.
services:
  cbc-transfer:
    build: .
    image: cbc-transfer:latest
    restart: unless-stopped
    ports:
      - "8080:8080"
    environment:
      # Required: the server refuses the container's 0.0.0.0 without it.
      CBC_TRANSFER_API_TOKEN: ${CBC_TRANSFER_API_TOKEN:?set a token}
      # An empty token means none.
      CBC_TRANSFER_CONTROL_TOKEN: ${CBC_TRANSFER_CONTROL_TOKEN:-}
      # Not empty: an empty number does not parse and the server would not
      # start. Threads is the training pool; match it to the cores given to
      # the container.
      CBC_TRANSFER_WORKERS: ${CBC_TRANSFER_WORKERS:-1}
      CBC_TRANSFER_THREADS: ${CBC_TRANSFER_THREADS:-2}
      CBC_TRANSFER_LOG_FORMAT: json
      CBC_TRANSFER_SHUTDOWN_TIMEOUT_S: "10"
    volumes:
      - data:/data
    healthcheck:
      test: ["CMD", "cbc-transfer", "healthcheck", "--url", "http://127.0.0.1:8080/healthz"]
      interval: 30s
      timeout: 10s
      start_period: 15s
      retries: 3
    # Longer than the shutdown timeout plus closing the database (up to 2 s),
    # so running jobs are handed back to the queue and the database is closed
    # before Docker sends SIGKILL.
    stop_grace_period: 30s

volumes:
  data:
