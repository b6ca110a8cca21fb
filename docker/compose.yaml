# docker compose -f docker/compose.yaml up --build
# Put one `role:token` per line in docker/tokens.txt first (roles: read, ingest, admin; tokens of
# at least 16 characters). The file is bind-mounted as it is, and the server runs as uid 10001,
# so make it readable by that uid only, e.g.:
#   printf 'admin:%s\n' "$(openssl rand -hex 24)" > docker/tokens.txt
#   sudo chown 10001 docker/tokens.txt && sudo chmod 600 docker/tokens.txt
# The database lives on the named volume `swarmloc-data` (mounted at /data); it survives
# `docker compose down` (not `down -v`) and image rebuilds.
name: swarmloc
services:
  swarmloc:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: swarmloc:latest
    ports:
      # SWARMLOC_PUBLISH: where the host publishes port 8080, a port or address:port
      # (e.g. 127.0.0.1:8080 to reach it from this host only); default 8080 on every interface.
      - "${SWARMLOC_PUBLISH:-8080}:8080"
    environment:
      SWARMLOC_TOKENS_FILE: /run/secrets/swarmloc_tokens
      RUST_LOG: info
      SWARMLOC_LOG_FORMAT: json
    secrets:
      - swarmloc_tokens
    volumes:
      - swarmloc-data:/data
    restart: unless-stopped
    stop_grace_period: 30s
volumes:
  swarmloc-data:
secrets:
  swarmloc_tokens:
    file: ./tokens.txt
