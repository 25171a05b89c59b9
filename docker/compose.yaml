# docker compose -f docker/compose.yaml up --build
# Tokens: docker compose -f docker/compose.yaml run --rm tlscarbon token create --role admin
services:
  tlscarbon:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: tlscarbon:latest
    command: ["serve"]
    ports:
      - "8080:8080"
    environment:
      TLSCARBON_BIND: "0.0.0.0:8080"
      TLSCARBON_DATA_DIR: /data
      TLSCARBON_MAX_UPLOAD_MB: "51200"
      TLSCARBON_WORKERS: "1"
      RUST_LOG: info
    volumes:
      - tlscarbon-data:/data
    restart: unless-stopped
volumes:
  tlscarbon-data:
