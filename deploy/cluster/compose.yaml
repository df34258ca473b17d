# Many processes on one Postgres (README, "When one machine is not enough"):
#
#   docker compose -f deploy/cluster/compose.yaml up -d gateway
#
# starts Postgres, two trainers, a /control replica and one port (8090) in
# front of them (gateway.conf beside this file). Compose names the project
# after this directory (`cluster`); `-p NAME` chooses another.
#
# Both variables are required, and compose says so before anything starts.
# The password goes into a database URL as it is: use URL-safe characters
# (`openssl rand -hex 32`).
#
# tests/deploy_consistency starts the binary with the environment and
# command `docker compose config` renders for each service here, against a
# throw-away Postgres made with the user, password and database the
# postgres service is given.

services:
  postgres:
    image: postgres:15
    restart: unless-stopped
    environment:
      POSTGRES_USER: cbc
      POSTGRES_DB: cbc
      POSTGRES_PASSWORD: ${CBC_CLUSTER_DB_PASSWORD:?set a database password}
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "cbc", "-d", "cbc"]
      interval: 5s
      timeout: 5s
      retries: 10

  # Trains jobs and answers the whole API; two of them share the queue.
  trainer:
    build: ../..
    image: cbc-transfer:latest
    restart: unless-stopped
    deploy:
      replicas: 2
    environment: &cluster-environment
      CBC_TRANSFER_DB: postgres://cbc:${CBC_CLUSTER_DB_PASSWORD:?set a database password}@postgres/cbc
      CBC_TRANSFER_API_TOKEN: ${CBC_TRANSFER_API_TOKEN:?set a token}
      # Passed on only when set: the server refuses an empty token.
      CBC_TRANSFER_CONTROL_TOKEN:
      CBC_TRANSFER_CONTROL_TOKEN_FILE:
      CBC_TRANSFER_WORKERS: ${CBC_TRANSFER_WORKERS:-1}
      CBC_TRANSFER_THREADS: ${CBC_TRANSFER_THREADS:-2}
      CBC_TRANSFER_LOG_FORMAT: json
      CBC_TRANSFER_SHUTDOWN_TIMEOUT_S: "10"
    depends_on:
      postgres:
        condition: service_healthy
    stop_grace_period: 30s

  # No workers: answers /control (and the rest of the API) from its snapshot.
  control:
    image: cbc-transfer:latest
    restart: unless-stopped
    environment:
      <<: *cluster-environment
      CBC_TRANSFER_CONTROL_ONLY: "true"
    depends_on:
      postgres:
        condition: service_healthy
      trainer:
        condition: service_started

  # One port: control queries to the replica, everything else to the trainers.
  gateway:
    image: nginx:1.27-alpine
    restart: unless-stopped
    ports:
      - "8090:8090"
    volumes:
      - ./gateway.conf:/etc/nginx/conf.d/default.conf:ro
    depends_on:
      - trainer
      - control

volumes:
  pgdata:
