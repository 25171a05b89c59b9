# Multi-stage build of the tlscarbon service. Mirrors the README's serve command:
#   tlscarbon serve --bind 0.0.0.0:8080 --data-dir /data
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY Cargo.toml Cargo.lock build.rs ./
COPY src ./src
COPY migrations ./migrations
RUN cargo build --release --locked && strip target/release/tlscarbon

FROM debian:bookworm-slim
RUN apt-get update && apt-get install -y --no-install-recommends ca-certificates && rm -rf /var/lib/apt/lists/* \
    && useradd --system --uid 10001 --home-dir /data tlscarbon && mkdir -p /data && chown tlscarbon /data
COPY --from=build /src/target/release/tlscarbon /usr/local/bin/tlscarbon
USER tlscarbon
ENV TLSCARBON_BIND=0.0.0.0:8080 \
    TLSCARBON_DATA_DIR=/data \
    RUST_LOG=info
VOLUME ["/data"]
EXPOSE 8080
HEALTHCHECK CMD ["bash", "-c", "exec 3<>/dev/tcp/127.0.0.1/8080"]
ENTRYPOINT ["tlscarbon"]
CMD ["serve"]
