# Where no container registry is reachable: the reference deployment with PostgreSQL and
# nginx built here from Debian's packages, on the debian:bookworm-slim that
# deploy/local-base-images.sh makes (which also makes the rust:1-bookworm the msg-server
# image builds on). Same services, env names, volumes, ports and nginx config as
# docker-compose.yml; only the two images differ. From the repository root:
#   sudo deploy/local-base-images.sh
#   docker compose -p msg-server -f deploy/docker-compose.yml -f deploy/docker-compose.local.yml up -d --build
services:
  postgres:
    image: msg-local/postgres:15
    build:
      context: local/postgres
  nginx:
    image: msg-local/nginx:1.22
    build:
      context: local/nginx
