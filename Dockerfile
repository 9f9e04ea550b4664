# eapshape: a two-stage build. The builder needs only the Rust toolchain and
# crates.io (no protoc, no system libraries); the runtime image holds the
# binary and runs it as a non-root user.
FROM rust:1.95-slim-bookworm AS build
WORKDIR /src
# Fetch and build dependencies first, so source edits reuse the layer.
COPY Cargo.toml Cargo.lock ./
RUN mkdir -p src benches \
    && echo 'fn main() {}' > src/main.rs \
    && touch src/lib.rs \
    && echo 'fn main() {}' > benches/solver.rs \
    && cargo build --release --locked \
    && rm -rf src benches
COPY src ./src
COPY benches ./benches
RUN touch src/main.rs src/lib.rs && cargo build --release --locked

FROM debian:bookworm-slim
RUN useradd --system --uid 10001 --home-dir /work eapshape \
    && mkdir -p /work && chown eapshape /work
COPY --from=build /src/target/release/eapshape /usr/local/bin/eapshape
USER eapshape
WORKDIR /work
ENTRYPOINT ["eapshape"]
CMD ["--help"]
