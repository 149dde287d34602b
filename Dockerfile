# bearing-slam estimator service.
#
#   docker build --network host -t bearing-slam:latest .      (or simply: .ci/container.sh)
#   docker run --rm --network host --read-only -v bslam-state:/var/lib/bslam bearing-slam:latest
#
# Safe by default: it listens on the host's loopback only (BSLAM_LISTEN=tcp/127.0.0.1:7447), so
# nothing off the machine can read or inject; to serve a network, give it an authenticated zenoh
# configuration (docs/security.md: mTLS + access control) and a tls/ endpoint. The root
# filesystem can be read-only: the service writes only its checkpoint, to /var/lib/bslam (a
# volume), and `--resume` restores the map from it after a restart (docs/checkpoint.md).
#
# Works with the classic builder (no BuildKit features) and builds the same here and on a machine
# with normal internet access:
# - FROM debian:bookworm-slim is either the official image or, where no registry is reachable, a
#   local debootstrap image under that name (.ci/container.sh makes it). The official slim image
#   has no Python, so the base stage installs python3/python3-venv only when they are missing.
# - An optional CA bundle `.build-ca.pem` in the build context (gitignored; .ci/container.sh
#   copies the host bundle there for a TLS-intercepting proxy) is given to pip as PIP_CERT.
#   It exists only in the build stage: the final image takes nothing but /opt/venv from there,
#   so neither the file nor any layer that held it is part of the image that is run or pushed.
# - Few, small layers: with the vfs storage driver every layer is a full copy of the filesystem.

FROM debian:bookworm-slim AS base
RUN set -eu; \
    if ! python3 -c 'import venv, ensurepip' >/dev/null 2>&1; then \
        apt-get update; \
        DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
            python3 python3-venv ca-certificates; \
        rm -rf /var/lib/apt/lists/*; \
    fi; \
    useradd --user-group --uid 10001 --create-home --home-dir /home/bslam \
        --shell /usr/sbin/nologin bslam
LABEL org.opencontainers.image.title="bearing-slam"
ENV PATH=/opt/venv/bin:$PATH \
    VIRTUAL_ENV=/opt/venv \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_NO_CACHE_DIR=1 \
    OPENBLAS_NUM_THREADS=1 \
    BSLAM_LISTEN=tcp/127.0.0.1:7447


# The sources, gathered in an empty stage so that copying them costs almost nothing.
FROM scratch AS src
LABEL org.opencontainers.image.title="bearing-slam"
COPY pyproject.toml README.md /src/
COPY service/ /src/service/
COPY drivers/ /src/drivers/
COPY sim/ /src/sim/
COPY config/zenoh/ /src/zenoh-configs/


FROM base AS build
# Dependencies first, in their own layer: rebuilt only when pyproject.toml or README.md change,
# not on every source edit. The project is installed here as an empty stub to resolve its
# dependency list from pyproject.toml, then removed; the real sources are installed below.
# `.build-ca.pem*` may match nothing: the classic builder accepts that only because
# pyproject.toml in the same COPY always matches (a COPY of the glob alone fails).
COPY pyproject.toml README.md .build-ca.pem* /tmp/bslam-deps/
RUN set -eu; \
    if [ -s /tmp/bslam-deps/.build-ca.pem ]; then export PIP_CERT=/tmp/bslam-deps/.build-ca.pem; fi; \
    python3 -m venv /opt/venv; \
    cd /tmp/bslam-deps; \
    for p in service drivers sim; do mkdir -p "$p"; touch "$p/__init__.py"; done; \
    /opt/venv/bin/pip install 'setuptools>=68' wheel; \
    /opt/venv/bin/pip install .; \
    /opt/venv/bin/pip uninstall -y bearing-slam; \
    cd /; rm -rf /tmp/bslam-deps

# The project itself (no dev extras); needs no network: the build backend is already in the venv.
COPY --from=src /src /tmp/bslam-src
RUN set -eu; \
    /opt/venv/bin/pip install --no-deps --no-build-isolation /tmp/bslam-src; \
    rm -rf /tmp/bslam-src; \
    cd /; /opt/venv/bin/python -c 'import service.cli, drivers, sim, zenoh, msgpack, numpy, scipy, pymavlink'


# The image that runs. The classic builder commits every instruction through a container, which
# under vfs costs a full copy of the filesystem (~20 s each on top of the 540 MB venv): so the
# runtime settings come first, on the small base (cached across source edits), and the venv last.
FROM base
RUN install -d -o bslam -g bslam -m 0750 /var/lib/bslam
COPY --from=src /src/zenoh-configs/ /usr/share/bslam/zenoh/
ENV BSLAM_CHECKPOINT_PATH=/var/lib/bslam/checkpoint.bslam
VOLUME /var/lib/bslam
USER bslam
WORKDIR /home/bslam
EXPOSE 7447
# `bslam health` exits 0 when the service in this container answers a zenoh query on its state key.
# Docker runs the first check one interval after the start, so "healthy" comes ~10 s at the earliest.
HEALTHCHECK --interval=10s --timeout=5s --start-period=30s --retries=3 CMD ["bslam", "health"]
ENTRYPOINT ["bslam", "run", "--resume"]
COPY --from=build /opt/venv /opt/venv
