# floorloc server image: the binary, the bundled model and the demo samples.
#   docker build -f deploy/Dockerfile -t floorloc .
#   docker run -p 50051:50051 -p 9464:9464 floorloc serve --demo
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked --bin floorloc

FROM debian:bookworm-slim
RUN useradd --system --uid 10001 --home /var/lib/floorloc floorloc \
 && mkdir -p /var/lib/floorloc && chown floorloc /var/lib/floorloc
COPY --from=build /src/target/release/floorloc /usr/local/bin/floorloc
COPY models /opt/floorloc/models
COPY examples/demo /opt/floorloc/examples/demo
WORKDIR /opt/floorloc
USER floorloc
ENV FLOORLOC_LISTEN=0.0.0.0:50051 \
    FLOORLOC_METRICS_LISTEN=0.0.0.0:9464 \
    FLOORLOC_DATA_DIR=/var/lib/floorloc \
    FLOORLOC_MODEL=/opt/floorloc/models/sloft-tiny \
    FLOORLOC_LOG_FORMAT=json
EXPOSE 50051 9464
ENTRYPOINT ["floorloc"]
CMD ["serve"]
