# Reference deployment: PostgreSQL, two msg-server replicas sharing it, nginx in front
# hashing on the session id (README: Replicas). From the repository root:
#   docker compose -p msg-server -f deploy/docker-compose.yml up -d --build
#   curl -s -X POST localhost:8080/v1/sessions -H 'Content-Type: application/json' -d '{}'
#   docker compose -p msg-server -f deploy/docker-compose.yml down      # -v also drops the data
# No registry reachable: add -f deploy/docker-compose.local.yml (PostgreSQL and nginx built
# from Debian's packages). Works with `docker compose` and Debian's docker-compose 1.29 (so
# the project name is given with -p, not in the file). MSG_PUBLISH sets nginx's published
# address (default 8080 on every interface; e.g. MSG_PUBLISH=127.0.0.1:8080).
# Change POSTGRES_PASSWORD (here and in MSG_STORE) before exposing anything.

x-replica: &replica
  build:
    context: ..
  image: msg-server
  depends_on:
    postgres:
      condition: service_healthy
  volumes:
    - hf-cache:/data/hf
  # Nothing but the volumes and /tmp is written. /data/sessions (the embedded store's folder,
  # unused with MSG_STORE) is a tmpfs so that Docker makes no anonymous volume for it.
  read_only: true
  tmpfs:
    - /tmp
    - /data/sessions
  healthcheck:
    # Ready: the model is loaded and warmed up.
    test: ["CMD", "curl", "-fsS", "http://127.0.0.1:8080/ready"]
    interval: 5s
    timeout: 3s
    start_period: 120s
    retries: 3
  restart: unless-stopped

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: msg
      POSTGRES_PASSWORD: change-me
      POSTGRES_DB: msg
    # A write cut off mid-transaction (its replica partitioned away) holds the lease row's
    # lock until PostgreSQL notices; this ends such a transaction after 10 s, so another
    # replica can take the session over (README: Replicas).
    command: ["postgres", "-c", "idle_in_transaction_session_timeout=10s"]
    volumes:
      - pg-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "msg", "-d", "msg"]
      interval: 2s
      timeout: 3s
      retries: 30

  replica-1:
    <<: *replica
    environment:
      MSG_STORE: postgres://msg:change-me@postgres:5432/msg
      # Where the other replica passes requests for this one's sessions.
      MSG_ADVERTISE_URL: http://replica-1:8080
      MSG_LEASE_TTL: 10s

  replica-2:
    <<: *replica
    environment:
      MSG_STORE: postgres://msg:change-me@postgres:5432/msg
      MSG_ADVERTISE_URL: http://replica-2:8080
      MSG_LEASE_TTL: 10s

  nginx:
    image: nginx:1.27
    depends_on:
      - replica-1
      - replica-2
    ports:
      - "${MSG_PUBLISH:-8080}:8080"
    volumes:
      - ./nginx/msg-server.conf:/etc/nginx/conf.d/default.conf:ro

volumes:
  pg-data:
  hf-cache:
