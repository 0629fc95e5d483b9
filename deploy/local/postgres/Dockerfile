# PostgreSQL from Debian's packages on the local debian:bookworm-slim (deploy/local-base-images.sh),
# standing in for the official postgres image where no registry is reachable
# (deploy/docker-compose.local.yml). What the compose file uses of the official image is the
# same here: POSTGRES_USER / POSTGRES_PASSWORD / POSTGRES_DB on first start, the data in
# /var/lib/postgresql/data (PGDATA), port 5432 on every address with password auth,
# pg_isready on PATH, `postgres -c NAME=VALUE ...` as the command. Debian bookworm's major
# version is 15 (the official image in docker-compose.yml is 16).
FROM debian:bookworm-slim
ENV PG_MAJOR=15
RUN apt-get update \
    && apt-get install -y --no-install-recommends postgresql-common \
    && sed -ri 's/#(create_main_cluster) .*$/\1 = false/' /etc/postgresql-common/createcluster.conf \
    && apt-get install -y --no-install-recommends "postgresql-$PG_MAJOR" \
    && rm -rf /var/lib/apt/lists/* \
    && mkdir -p /var/lib/postgresql/data /var/run/postgresql \
    && chown -R postgres:postgres /var/lib/postgresql /var/run/postgresql \
    && chmod 700 /var/lib/postgresql/data
ENV PATH=/usr/lib/postgresql/$PG_MAJOR/bin:$PATH \
    PGDATA=/var/lib/postgresql/data
COPY docker-entrypoint.sh /usr/local/bin/docker-entrypoint.sh
VOLUME /var/lib/postgresql/data
USER postgres
EXPOSE 5432
# Fast shutdown, as the official image.
STOPSIGNAL SIGINT
ENTRYPOINT ["docker-entrypoint.sh"]
CMD ["postgres"]
