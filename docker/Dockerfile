# syntax=docker/dockerfile:1
# Multi-stage build of the swarmloc server.
#   docker build -f docker/Dockerfile -t swarmloc .
#   docker run -p 8080:8080 -v swarmloc-data:/data -e SWARMLOC_TOKENS='admin:<a long secret>' swarmloc
# A non-loopback bind needs tokens (or SWARMLOC_INSECURE=true): see README "Security model".

ARG RUST_IMAGE=rust:1.95-slim-bookworm
ARG RUNTIME_IMAGE=debian:bookworm-slim

FROM ${RUST_IMAGE} AS build
WORKDIR /src
# Dependencies first, in a layer of their own, so that a source change does not rebuild them:
# the manifest with stub sources builds every dependency. The manifest's targets must resolve
# (`default-run`, the `[[bench]]` entries), hence the benches; a failure here fails the build.
COPY Cargo.toml Cargo.lock ./
COPY benches benches
RUN mkdir src && echo 'fn main() {}' > src/main.rs && touch src/lib.rs \
    && cargo build --release --locked --bin swarmloc
COPY src src
COPY migrations migrations
COPY static static
# The copied sources may carry older times than the stub build's outputs: touch the crate roots
# so that cargo rebuilds the swarmloc crate (and only it).
RUN touch src/main.rs src/lib.rs && cargo build --release --locked --bin swarmloc \
    && strip target/release/swarmloc

FROM ${RUNTIME_IMAGE}
RUN useradd --system --uid 10001 --home-dir /data --shell /usr/sbin/nologin swarmloc \
    && mkdir -p /data && chown swarmloc:swarmloc /data
COPY --from=build /src/target/release/swarmloc /usr/local/bin/swarmloc
USER swarmloc
WORKDIR /data
VOLUME ["/data"]
ENV SWARMLOC_BIND=0.0.0.0:8080 \
    SWARMLOC_DB=/data/swarmloc.db
EXPOSE 8080
HEALTHCHECK --interval=10s --timeout=3s --start-period=10s --retries=3 \
    CMD ["swarmloc", "healthcheck", "--url", "http://127.0.0.1:8080/healthz"]
ENTRYPOINT ["swarmloc"]
CMD ["serve"]
