# tgv-twin on Debian bookworm: Blender from Debian, libtorch through the same
# scripts/setup as on a workstation, the release binary as the entrypoint.
#   docker build -t tgv-twin .                                  the full tool (default target)
#   docker build --target metrology -t tgv-twin-metrology .     without libtorch and tgv-twin-ppo (no train/compare/run)
# The toolchain pinned to the one the project is built and tested with (rust-version 1.89 at least).
FROM rust:1.95-bookworm AS build
RUN apt-get update && apt-get install -y --no-install-recommends python3 python3-pip python3-venv \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/tgv-twin
COPY . .
# TGV_BLENDER skips Blender in the build stage: only the runtime image needs it.
RUN TGV_BLENDER=none PYTHON=python3 scripts/build

FROM rust:1.95-bookworm AS build-metrology
WORKDIR /opt/tgv-twin
COPY . .
RUN TGV_BLENDER=none scripts/setup --no-rl && cargo build --locked --release --bin tgv-twin

# What both images share: Blender, a font for figures, the shipped scenes and worker scripts
# (found at /opt/tgv-twin from any folder), WORKDIR /work for the user's files.
FROM debian:bookworm-slim AS runtime
RUN apt-get update && apt-get install -y --no-install-recommends blender fonts-dejavu-core ca-certificates \
    && rm -rf /var/lib/apt/lists/*
COPY scenes /opt/tgv-twin/scenes
COPY blender_scripts /opt/tgv-twin/blender_scripts
# Not root: a user of its own, uid 1000, owning /work (mount your files there).
RUN useradd --create-home --uid 1000 tgv && mkdir -p /work && chown tgv:tgv /work
USER tgv
WORKDIR /work
ENV TGV_BLENDER=/usr/bin/blender
ENTRYPOINT ["tgv-twin"]

FROM runtime AS metrology
COPY --from=build-metrology /opt/tgv-twin/target/release/tgv-twin /usr/local/bin/tgv-twin

# The default target, last: the full tool with libtorch.
FROM runtime AS full
# tgv-twin-ppo's rpath points at /opt/tgv-twin/.libtorch/lib: keep that path.
COPY --from=build /opt/tgv-twin/.libtorch/lib /opt/tgv-twin/.libtorch/lib
# tgv-twin runs tgv-twin-ppo, found beside it, for the commands that train PPO.
COPY --from=build /opt/tgv-twin/target/release/tgv-twin /opt/tgv-twin/target/release/tgv-twin-ppo /usr/local/bin/
