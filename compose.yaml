# docker compose up -d    (reads CBC_TRANSFER_API_TOKEN from the shell or .env)
#
# Many processes on one Postgres (README, "When one machine is not enough"):
# docker compose --profile cluster up -d gateway
# starts Postgres, two trainers, a /control replica and one port (8090) in
# front of them; the single-process service above is not started then.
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

  # ---- profile `cluster` -------------------------------------------------
  postgres:
    profiles: [cluster]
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
    profiles: [cluster]
    build: .
    image: cbc-transfer:latest
    restart: unless-stopped
    deploy:
      replicas: 2
    environment: &cluster-environment
      CBC_TRANSFER_DB: postgres://cbc:${CBC_CLUSTER_DB_PASSWORD}@postgres/cbc
      CBC_TRANSFER_API_TOKEN: ${CBC_TRANSFER_API_TOKEN:?set a token}
      CBC_TRANSFER_CONTROL_TOKEN: ${CBC_TRANSFER_CONTROL_TOKEN:-}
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
    profiles: [cluster]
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
    profiles: [cluster]
    image: nginx:1.27-alpine
    restart: unless-stopped
    ports:
      - "8090:8090"
    volumes:
      - ./deploy/cluster-gateway.conf:/etc/nginx/conf.d/default.conf:ro
    depends_on:
      - trainer
      - control

volumes:
  data:
  pgdata:
