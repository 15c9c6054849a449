# tgv-twin on Debian bookworm: Blender from Debian, libtorch through the same
# scripts/setup as on a workstation, the release binary as the entrypoint.
FROM rust:1-bookworm AS build
RUN apt-get update && apt-get install -y --no-install-recommends python3 python3-pip python3-venv \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/tgv-twin
COPY . .
# TGV_BLENDER skips Blender in the build stage: only the runtime image needs it.
RUN TGV_BLENDER=none PYTHON=python3 scripts/setup && cargo build --locked --release

FROM debian:bookworm-slim
RUN apt-get update && apt-get install -y --no-install-recommends blender fonts-dejavu-core ca-certificates \
    && rm -rf /var/lib/apt/lists/*
# The binary's rpath points at /opt/tgv-twin/.libtorch/lib: keep that path.
COPY --from=build /opt/tgv-twin/.libtorch/lib /opt/tgv-twin/.libtorch/lib
COPY --from=build /opt/tgv-twin/target/release/tgv-twin /usr/local/bin/tgv-twin
COPY --from=build /opt/tgv-twin/scenes /opt/tgv-twin/scenes
COPY --from=build /opt/tgv-twin/blender_scripts /opt/tgv-twin/blender_scripts
WORKDIR /work
ENV TGV_BLENDER=/usr/bin/blender
ENTRYPOINT ["tgv-twin"]
