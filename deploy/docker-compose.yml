# Reference deployment: PostgreSQL, two msg-server replicas sharing it, nginx in front
# hashing on the session id (README: Replicas). From the repository root:
#   docker compose -f deploy/docker-compose.yml up --build
#   curl -s -X POST localhost:8080/v1/sessions -H 'Content-Type: application/json' -d '{}'
# Change POSTGRES_PASSWORD (here and in MSG_STORE) before exposing anything.
name: msg-server

x-replica: &replica
  build:
    context: ..
  image: msg-server
  depends_on:
    postgres:
      condition: service_healthy
  volumes:
    - hf-cache:/data/hf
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
      - "8080:8080"
    volumes:
      - ./nginx/msg-server.conf:/etc/nginx/conf.d/default.conf:ro

volumes:
  pg-data:
  hf-cache:
