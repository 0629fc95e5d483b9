# nginx from Debian's packages on the local debian:bookworm-slim (deploy/local-base-images.sh),
# standing in for the official nginx image where no registry is reachable
# (deploy/docker-compose.local.yml). As there: /etc/nginx/conf.d/*.conf is included in the
# http{} block (compose mounts deploy/nginx/msg-server.conf as conf.d/default.conf), logs go
# to the container's output, `nginx -g 'daemon off;'` runs in the foreground. Debian
# bookworm's nginx is 1.22 (the official image in docker-compose.yml is 1.27).
FROM debian:bookworm-slim
RUN apt-get update \
    && apt-get install -y --no-install-recommends nginx \
    && rm -rf /var/lib/apt/lists/* \
    && rm -f /etc/nginx/sites-enabled/default \
    && ln -sf /dev/stdout /var/log/nginx/access.log \
    && ln -sf /dev/stderr /var/log/nginx/error.log
EXPOSE 8080
STOPSIGNAL SIGQUIT
CMD ["nginx", "-g", "daemon off;"]
