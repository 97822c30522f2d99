# rlattack HTTP service image.
#
#   docker build -f docker/Dockerfile -t rlattack .        (from the repository root)
#   docker run --rm -p 127.0.0.1:8080:8080 rlattack
#
# Stages: chef (toolchain + cargo-chef) → planner (dependency recipe) → builder (dependencies
# cooked in their own cached layer, then the crate, `--locked` release) → runtime (debian slim,
# non-root, the bundled policies inside). No `target-cpu=native`: the image runs on any x86-64.

# zip 9.9 (via candle-core) needs Rust ≥ 1.89; CI and development use 1.95.
ARG RUST_VERSION=1.95

FROM rust:${RUST_VERSION}-slim-bookworm AS chef
RUN cargo install cargo-chef --locked --version 0.1.78
WORKDIR /src

FROM chef AS planner
COPY . .
RUN cargo chef prepare --recipe-path recipe.json

FROM chef AS builder
COPY --from=planner /src/recipe.json recipe.json
# Dependencies only: this layer is reused until Cargo.toml/Cargo.lock change.
RUN cargo chef cook --release --locked --recipe-path recipe.json
COPY . .
# The service, and the evaluator the Kubernetes Jobs run (deploy/k8s/eval).
RUN cargo build --release --locked --bin rlattack \
    && cargo build --release --locked -p racecar --bin racecar

FROM debian:bookworm-slim AS runtime
# curl is for the HEALTHCHECK only.
RUN apt-get update \
    && apt-get install -y --no-install-recommends ca-certificates curl \
    && rm -rf /var/lib/apt/lists/* \
    && groupadd --system --gid 10001 rlattack \
    && useradd --system --uid 10001 --gid 10001 --home-dir /app --shell /usr/sbin/nologin rlattack
WORKDIR /app
COPY --from=builder /src/target/release/rlattack /usr/local/bin/rlattack
COPY --from=builder /src/target/release/racecar /usr/local/bin/racecar
COPY policies/ /app/policies/
ENV RAYON_NUM_THREADS=1 \
    RLATTACK_HOST=0.0.0.0 \
    RLATTACK_PORT=8080 \
    RLATTACK_POLICY_DIR=/app/policies \
    RLATTACK_LOG_FORMAT=json
USER 10001:10001
EXPOSE 8080
HEALTHCHECK --interval=10s --timeout=3s --start-period=10s --retries=3 \
    CMD ["curl", "-fsS", "-o", "/dev/null", "http://127.0.0.1:8080/health"]
STOPSIGNAL SIGTERM
ENTRYPOINT ["rlattack", "serve"]
