# The distributed form: PostgreSQL as the shared queue and store, an S3-compatible server for
# the scans, one stateless API node and two workers (scale with --scale worker=N).
#   docker compose -f docker/compose.distributed.yaml up --build
#   docker compose -f docker/compose.distributed.yaml run --rm api token create --role admin
# The S3 server is s3s-fs (crates.io), the one `.ci/run` tests against; any S3 service (AWS,
# MinIO, Ceph, Garage) works by changing the AWS_* variables and TLSCARBON_STORE.
# Change the passwords and keys below before exposing anything.
x-tlscarbon: &tlscarbon
  build:
    context: ..
    dockerfile: docker/Dockerfile
  image: tlscarbon:latest
  environment: &env
    TLSCARBON_DATABASE_URL: postgres://tlscarbon:tlscarbon@postgres:5432/tlscarbon
    TLSCARBON_STORE: s3://tlscarbon/scans
    TLSCARBON_DATA_DIR: /data
    AWS_ENDPOINT: http://s3:8014
    AWS_ALLOW_HTTP: "true"
    AWS_REGION: us-east-1
    AWS_ACCESS_KEY_ID: tlscarbon
    AWS_SECRET_ACCESS_KEY: change-me-too
    RUST_LOG: info
  depends_on:
    postgres:
      condition: service_healthy
    s3:
      condition: service_started
  restart: unless-stopped

services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: tlscarbon
      POSTGRES_PASSWORD: tlscarbon
      POSTGRES_DB: tlscarbon
    volumes:
      - pg-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "tlscarbon"]
      interval: 2s
      retries: 30
    restart: unless-stopped

  s3:
    build:
      dockerfile_inline: |
        FROM rust:1.95-bookworm
        RUN cargo install --locked s3s-fs --version 0.14.1 --features binary
    entrypoint: ["sh", "-c", "mkdir -p /s3/tlscarbon && exec s3s-fs --host 0.0.0.0 --port 8014 --access-key tlscarbon --secret-key change-me-too /s3"]
    volumes:
      - s3-data:/s3
    restart: unless-stopped

  # Stateless: any number behind a load balancer (resumable uploads stage their chunks on the
  # node that took them, so route one upload to one node, e.g. by its Location URL).
  api:
    <<: *tlscarbon
    command: ["serve", "--no-workers"]
    environment:
      <<: *env
      TLSCARBON_BIND: 0.0.0.0:8080
    ports:
      - "8080:8080"
    volumes:
      - api-data:/data

  # Claims and runs jobs; each keeps a cache of fetched scans in its own /data/cache.
  worker:
    <<: *tlscarbon
    command: ["worker"]
    deploy:
      replicas: 2
    healthcheck:
      disable: true

volumes:
  pg-data:
  s3-data:
  api-data:
