# Builds the `ofvl` binary and a slim runtime image. The base model the project ships
# (models/base) is copied in with its rooms' maps, sampled here from the rooms rendered for
# it (scripts/base-maps; the rooms themselves stay behind), so a container serves at once.
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --bin ofvl
RUN scripts/base-rooms /tmp/rooms && scripts/base-maps /tmp/rooms /src/base-model \
    && rm -rf /tmp/rooms

FROM debian:bookworm-slim
RUN apt-get update && apt-get install -y --no-install-recommends ca-certificates \
    && rm -rf /var/lib/apt/lists/*
COPY --from=build /src/target/release/ofvl /usr/local/bin/ofvl
COPY --from=build /src/base-model /opt/ofvl/base-model
ENV OFVL_DATA=/var/lib/ofvl OFVL_IMPORT=/opt/ofvl/base-model
EXPOSE 8080
ENTRYPOINT ["ofvl"]
CMD ["serve", "--addr", "0.0.0.0:8080", "--data", "/var/lib/ofvl"]
