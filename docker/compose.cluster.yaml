# A swarmloc cluster (README "Cluster"): PostgreSQL, a three-node NATS JetStream cluster, two
# front ends and two workers.
#   docker compose -f docker/compose.cluster.yaml up --build
# Tokens as for docker/compose.yaml: one `role:token` per line in docker/tokens.txt, readable by
# uid 10001. The front ends publish on 8080 and 8081 of the host (put a load balancer before them,
# or point each reference node at one); the workers serve /healthz and /metrics only.
# PostgreSQL's password: SWARMLOC_PG_PASSWORD (default `swarmloc`; set your own).
# Streams and buckets are replicated on the three NATS servers (--nats-replicas 3): an
# acknowledged batch is on two of them at least, and the cluster goes on with one of them down.
name: swarmloc-cluster

x-swarmloc: &swarmloc
  build:
    context: ..
    dockerfile: docker/Dockerfile
  image: swarmloc:latest
  restart: unless-stopped
  stop_grace_period: 30s
  depends_on: [postgres, nats-1, nats-2, nats-3]
  secrets: [swarmloc_tokens]

x-env: &env
  SWARMLOC_DB: postgres://swarmloc:${SWARMLOC_PG_PASSWORD:-swarmloc}@postgres:5432/swarmloc
  SWARMLOC_NATS: nats://nats-1:4222,nats://nats-2:4222,nats://nats-3:4222
  SWARMLOC_NATS_REPLICAS: "3"
  SWARMLOC_NATS_PARTITIONS: "16"
  SWARMLOC_TOKENS_FILE: /run/secrets/swarmloc_tokens
  RUST_LOG: info
  SWARMLOC_LOG_FORMAT: json

x-nats: &nats
  image: nats:2.10-alpine
  restart: unless-stopped

services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: swarmloc
      POSTGRES_PASSWORD: ${SWARMLOC_PG_PASSWORD:-swarmloc}
      POSTGRES_DB: swarmloc
    volumes:
      - pg-data:/var/lib/postgresql/data
    restart: unless-stopped

  nats-1:
    <<: *nats
    command: ["-js", "-sd", "/data", "--server_name", "nats-1", "--cluster_name", "swarmloc",
              "--cluster", "nats://0.0.0.0:6222", "--routes", "nats://nats-2:6222,nats://nats-3:6222"]
    volumes: [nats-1:/data]
  nats-2:
    <<: *nats
    command: ["-js", "-sd", "/data", "--server_name", "nats-2", "--cluster_name", "swarmloc",
              "--cluster", "nats://0.0.0.0:6222", "--routes", "nats://nats-1:6222,nats://nats-3:6222"]
    volumes: [nats-2:/data]
  nats-3:
    <<: *nats
    command: ["-js", "-sd", "/data", "--server_name", "nats-3", "--cluster_name", "swarmloc",
              "--cluster", "nats://0.0.0.0:6222", "--routes", "nats://nats-1:6222,nats://nats-2:6222"]
    volumes: [nats-3:/data]

  frontend-1:
    <<: *swarmloc
    environment:
      <<: *env
      SWARMLOC_ROLE: frontend
      SWARMLOC_NATS_INSTANCE: frontend-1
    ports: ["${SWARMLOC_PUBLISH_1:-8080}:8080"]
  frontend-2:
    <<: *swarmloc
    environment:
      <<: *env
      SWARMLOC_ROLE: frontend
      SWARMLOC_NATS_INSTANCE: frontend-2
    ports: ["${SWARMLOC_PUBLISH_2:-8081}:8080"]
  worker-1:
    <<: *swarmloc
    environment:
      <<: *env
      SWARMLOC_ROLE: worker
      SWARMLOC_NATS_INSTANCE: worker-1
  worker-2:
    <<: *swarmloc
    environment:
      <<: *env
      SWARMLOC_ROLE: worker
      SWARMLOC_NATS_INSTANCE: worker-2

volumes:
  pg-data:
  nats-1:
  nats-2:
  nats-3:

secrets:
  swarmloc_tokens:
    file: ./tokens.txt
