# msg-server: multi-stage build. The build command is the one .ci/run runs, so CI proves it.
#   docker build -t msg-server .
#   docker run -d -p 8080:8080 --read-only --tmpfs /tmp \
#     -v msg-hf:/data/hf -v msg-sessions:/data/sessions msg-server
# Weights come from the Hugging Face hub on first start (cached in the volume), or mount
# local ones read-only and pass --dinov2 /weights/dinov2-base --aomsg /weights/aomsg-s-4.pth.
# It runs as uid/gid 10001 and writes only to the two volumes and /tmp (tests/docker/run.sh
# runs it so). Where no registry is reachable, deploy/local-base-images.sh makes the two
# base images locally.

FROM rust:1-bookworm AS build
WORKDIR /src
# build.rs fetches Intel MKL and oneDNN (libdnnl.so.3, which runs the f32 GEMMs where MKL would
# not use AVX-512: AMD CPUs) from PyPI with python3 (build/fetch_wheel.py) into $CARGO_HOME, in
# its own layer below, so code changes neither fetch nor rebuild them again. A build that
# cannot get either fails here instead of shipping the slow kernels.
RUN apt-get update && apt-get install -y --no-install-recommends python3 \
    && rm -rf /var/lib/apt/lists/*
ENV MSG_REQUIRE_MKL=1 MSG_REQUIRE_DNNL=1
# Dependencies first, with placeholder sources and build script, so neither code nor
# build.rs changes rebuild them.
COPY Cargo.toml Cargo.lock ./
RUN mkdir src && echo 'fn main() {}' > src/main.rs && touch src/lib.rs && echo 'fn main() {}' > build.rs \
    && cargo build --release --locked \
    && rm -rf src build.rs target/release/msg-server target/release/deps/msg_server* target/release/deps/libmsg_server* \
        target/release/.fingerprint/msg-server-* target/release/build/msg-server-*
# The build script, which fetches MKL and oneDNN (once per build.rs change).
COPY build.rs ./
COPY build ./build
RUN mkdir src && echo 'fn main() {}' > src/main.rs && touch src/lib.rs \
    && cargo build --release --locked \
    && rm -rf src target/release/msg-server target/release/deps/msg_server* target/release/deps/libmsg_server* \
        target/release/.fingerprint/msg-server-*
COPY src ./src
COPY weights ./weights
COPY assets ./assets
# The shared library the binary links (its rpath names the cache here, not in the image).
RUN cargo build --release --locked \
    && mkdir -p /out/lib && cp "$(ldd target/release/msg-server | awk '/libdnnl/ {print $3}')" /out/lib/

FROM debian:bookworm-slim
RUN apt-get update \
    && apt-get install -y --no-install-recommends ca-certificates curl libgomp1 \
    && rm -rf /var/lib/apt/lists/* \
    && groupadd --system --gid 10001 msg && useradd --system --create-home --uid 10001 --gid msg msg \
    && mkdir -p /data/hf /data/sessions && chown msg /data/hf /data/sessions
COPY --from=build /out/lib/ /usr/local/lib/
COPY --from=build /src/target/release/msg-server /usr/local/bin/msg-server
# An image whose binary cannot find a library fails here, not at `docker run`.
RUN ldconfig && ! ldd /usr/local/bin/msg-server | grep "not found"
ENV HF_HOME=/data/hf \
    MSG_DATA_DIR=/data/sessions \
    MSG_HOST=0.0.0.0 \
    MSG_PORT=8080 \
    RUST_LOG=info
# Sessions (the redb database) survive container restarts only on a volume.
VOLUME ["/data/hf", "/data/sessions"]
USER msg
EXPOSE 8080
# Liveness only: /health answers while weights download and load; /ready says when frames are accepted.
HEALTHCHECK --interval=30s --timeout=5s --start-period=20s --retries=3 \
    CMD curl -fsS http://127.0.0.1:8080/health || exit 1
ENTRYPOINT ["msg-server"]
CMD ["serve"]
