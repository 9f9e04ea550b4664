# eapshape: a two-stage build. The builder needs only the Rust toolchain and
# crates.io (the protobuf schema is compiled by a pure-Rust compiler, SQLite
# is bundled); the runtime image holds the binary and runs it as a non-root
# user, storing in the volume /data.
# Base images by full version (the registry digests could not be resolved
# where this was written; pin them with `@sha256:` where a registry answers).
FROM rust:1.95.0-slim-bookworm AS build
WORKDIR /src
# Build the dependencies first, so source edits reuse this layer.
COPY Cargo.toml Cargo.lock build.rs ./
COPY proto ./proto
RUN mkdir -p src benches \
    && echo 'fn main() {}' > src/main.rs \
    && touch src/lib.rs \
    && echo 'fn main() {}' > benches/solver.rs \
    && echo 'fn main() {}' > benches/service_load.rs \
    && cargo build --release --locked --bin eapshape \
    && rm -rf src benches
COPY src ./src
COPY migrations ./migrations
COPY benches ./benches
RUN touch src/main.rs src/lib.rs && cargo build --release --locked --bin eapshape

FROM debian:12-slim
RUN useradd --system --uid 10001 --home-dir /data eapshape \
    && mkdir -p /data && chown eapshape /data
COPY --from=build /src/target/release/eapshape /usr/local/bin/eapshape
USER eapshape
WORKDIR /data
VOLUME ["/data"]
ENV EAPSHAPE_HTTP_ADDR=0.0.0.0:8080 \
    EAPSHAPE_GRPC_ADDR=0.0.0.0:50051 \
    DATABASE_URL=sqlite:///data/eapshape.db \
    RUST_LOG=info
EXPOSE 8080 50051
# The process answers on /healthz; `eapshape probe` is the image's own
# client (the slim image has no curl).
HEALTHCHECK --interval=10s --timeout=3s --start-period=5s --retries=3 \
    CMD ["eapshape", "probe", "http://127.0.0.1:8080/healthz"]
# SIGTERM (docker stop) drains: running jobs get EAPSHAPE_GRACE_S to finish.
STOPSIGNAL SIGTERM
ENTRYPOINT ["eapshape"]
CMD ["serve"]
