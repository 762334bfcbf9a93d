# Builds the `ofvl` binary and a slim runtime image. The base model the project ships
# (models/) is copied in, so a container serves at once.
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --bin ofvl

FROM debian:bookworm-slim
RUN apt-get update && apt-get install -y --no-install-recommends ca-certificates \
    && rm -rf /var/lib/apt/lists/*
COPY --from=build /src/target/release/ofvl /usr/local/bin/ofvl
COPY --from=build /src/models /opt/ofvl/models
ENV OFVL_DATA=/var/lib/ofvl
EXPOSE 8080
ENTRYPOINT ["ofvl"]
CMD ["serve", "--addr", "0.0.0.0:8080", "--data", "/var/lib/ofvl"]
