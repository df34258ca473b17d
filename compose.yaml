# docker compose up -d    (reads CBC_TRANSFER_API_TOKEN from the shell or .env)
#
# Many processes on one Postgres: deploy/cluster/compose.yaml (README, "When
# one machine is not enough"). It is a file of its own, not a profile here:
# compose interpolates every service of a file before it applies profiles,
# so the cluster's required database password would stop this file too.
#
# tests/deploy_consistency keeps this file in agreement with the Dockerfile
# and the binary, and starts the binary with the environment and command
# `docker compose config` renders for each service.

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
      # Optional, and passed on only when set (a name without a value): the
      # server refuses an empty token, so `${…:-}` would stop it.
      CBC_TRANSFER_CONTROL_TOKEN:
      CBC_TRANSFER_CONTROL_TOKEN_FILE:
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
