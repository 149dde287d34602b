#!/usr/bin/env bash
# Build the bearing-slam container image on this kind of machine, from nothing.
#
# Usage (as root, from anywhere):
#   .ci/container.sh                 engine up, base image, then build bearing-slam:latest
#   .ci/container.sh --engine-only   only make sure the engine runs and the base image exists
#   .ci/container.sh -t TAG -f FILE  build another tag / Dockerfile (FILE relative to the root)
#   .ci/container.sh -- ARGS...      extra arguments for `docker build` (e.g. --no-cache)
#
# Steps, each skipped when already done (a second run takes seconds):
#   1. apt-get install docker.io and debootstrap if dockerd / debootstrap are missing
#   2. start dockerd in the background if no daemon answers:
#        dockerd --storage-driver=vfs --bridge=none --iptables=false   (log: $BSLAM_DOCKERD_LOG)
#      it is left running; host networking only (`--network host` for build and run)
#   3. make the base image debian:bookworm-slim with debootstrap + `docker import` if it is absent
#      (no registry is reachable here); the rootfs tarball is cached under $BSLAM_CACHE_DIR
#   4. copy the host CA bundle to .build-ca.pem (gitignored, for the TLS-intercepting proxy pip
#      goes through; removed again on exit) and run `docker build --network host` from the project
#      root, classic builder: first `--target build -t bearing-slam:build-stage` (keeps the
#      dependency layer cached), then `-t TAG`
#   5. prune this project's superseded (dangling, label org.opencontainers.image.title=bearing-slam)
#      images: the vfs driver stores every layer as a full copy, ~2.7 GB for one build
#
# Times on this machine (2 cores): apt-get install ~15 s; dockerd ~1 s; debootstrap 45-170 s;
# first build 3-4 min (pip downloads through the proxy); rebuild after a source edit ~35-60 s;
# nothing to do ~10 s. `docker run` of the image takes ~7-10 s itself (vfs copies the rootfs).
#
# Environment: BSLAM_IMAGE (default bearing-slam:latest), BSLAM_DOCKERD_LOG (default
# /tmp/bslam-dockerd.log), BSLAM_CACHE_DIR (default /var/cache/bslam), BSLAM_ENGINE_WAIT (s, 60).
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
IMAGE="${BSLAM_IMAGE:-bearing-slam:latest}"
DOCKERFILE="Dockerfile"
ENGINE_ONLY=0
BASE_IMAGE="debian:bookworm-slim"
SUITE="bookworm"
INCLUDE="python3,python3-venv,ca-certificates"
DOCKERD_LOG="${BSLAM_DOCKERD_LOG:-/tmp/bslam-dockerd.log}"
CACHE_DIR="${BSLAM_CACHE_DIR:-/var/cache/bslam}"
ENGINE_WAIT="${BSLAM_ENGINE_WAIT:-60}"
HOST_CA="/etc/ssl/certs/ca-certificates.crt"
BUILD_ARGS=()

while [ $# -gt 0 ]; do
    case "$1" in
        -t|--tag) IMAGE="$2"; shift 2 ;;
        -f|--file) DOCKERFILE="$2"; shift 2 ;;
        --engine-only) ENGINE_ONLY=1; shift ;;
        --) shift; BUILD_ARGS=("$@"); break ;;
        -h|--help) awk 'NR > 1 && /^#/ { sub(/^# ?/, ""); print; next } NR > 1 { exit }' "${BASH_SOURCE[0]}"; exit 0 ;;
        *) echo "container.sh: unknown argument: $1 (see --help)" >&2; exit 2 ;;
    esac
done

# No BuildKit/buildx here: always use the classic builder, whichever docker CLI is on PATH.
export DOCKER_BUILDKIT=0

say() { printf '[container] %s\n' "$*"; }
die() {
    printf '\n[container] ERROR: %s\n' "$*" >&2
    exit 1
}
now() { date +%s.%N; }
since() { awk -v a="$1" -v b="$(now)" 'BEGIN { printf "%.1f", b - a }'; }

[ "$(id -u)" -eq 0 ] || die "must run as root (installs packages, starts dockerd, runs debootstrap)"

T_ALL=$(now)

# --- 1. packages --------------------------------------------------------------------------------
need=()
command -v dockerd >/dev/null 2>&1 || need+=(docker.io)
command -v docker >/dev/null 2>&1 || need+=(docker.io)
command -v debootstrap >/dev/null 2>&1 || need+=(debootstrap)
if [ ${#need[@]} -gt 0 ]; then
    mapfile -t need < <(printf '%s\n' "${need[@]}" | sort -u)
    say "installing ${need[*]} ..."
    t=$(now)
    # Keep the package scripts from starting a daemon of their own (default flags would make a
    # bridge on a private range); dockerd is started below with the flags this machine needs.
    made_policy=0
    if [ ! -e /usr/sbin/policy-rc.d ]; then
        printf '#!/bin/sh\nexit 101\n' >/usr/sbin/policy-rc.d
        chmod +x /usr/sbin/policy-rc.d
        made_policy=1
    fi
    apt-get update -q >/dev/null || { [ $made_policy = 1 ] && rm -f /usr/sbin/policy-rc.d; die "apt-get update failed"; }
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends "${need[@]}" >/dev/null \
        || { [ $made_policy = 1 ] && rm -f /usr/sbin/policy-rc.d; die "apt-get install ${need[*]} failed"; }
    [ $made_policy = 1 ] && rm -f /usr/sbin/policy-rc.d
    say "installed ${need[*]} in $(since "$t") s"
else
    say "docker and debootstrap present"
fi

# --- 2. engine ----------------------------------------------------------------------------------
engine_up() { timeout 10 docker info >/dev/null 2>&1; }
# Is PID a live (not zombie) process named NAME?
alive_as() {
    local pid="$1" name="$2" state
    [ -n "$pid" ] && [ "$(cat "/proc/$pid/comm" 2>/dev/null)" = "$name" ] || return 1
    state="$(sed 's/^.*) //' "/proc/$pid/stat" 2>/dev/null | cut -d' ' -f1)"
    [ -n "$state" ] && [ "$state" != Z ] && [ "$state" != X ]
}
# A live dockerd owns /var/run/docker.pid.
dockerd_alive() { alive_as "$(cat /var/run/docker.pid 2>/dev/null || true)" dockerd; }
DOCKERD_PID=""
start_dockerd() {
    say "starting dockerd --storage-driver=vfs --bridge=none --iptables=false (log: $DOCKERD_LOG)"
    printf '\n==== %s container.sh starting dockerd\n' "$(date -Is)" >>"$DOCKERD_LOG"
    # A pid file left by a killed daemon (its pid gone, a zombie or reused) stops dockerd cold.
    # So does one of its containerd child (dockerd then waits for a containerd that is gone).
    dockerd_alive || rm -f /var/run/docker.pid
    alive_as "$(cat /var/run/docker/containerd/containerd.pid 2>/dev/null || true)" containerd \
        || rm -f /var/run/docker/containerd/containerd.pid
    setsid nohup dockerd --storage-driver=vfs --bridge=none --iptables=false \
        </dev/null >>"$DOCKERD_LOG" 2>&1 &
    DOCKERD_PID=$!
}

if engine_up; then
    say "docker engine already answering"
else
    t=$(now)
    if dockerd_alive; then
        say "dockerd (pid $(cat /var/run/docker.pid)) is running but not answering yet; waiting"
    else
        start_dockerd
    fi
    deadline=$(( $(date +%s) + ENGINE_WAIT ))
    until { [ -n "${DOCKER_HOST:-}" ] || [ -S /var/run/docker.sock ]; } && engine_up; do
        # Ours is gone (checked twice, 0.5 s apart: its pid runs setsid/nohup before dockerd).
        if [ -n "$DOCKERD_PID" ] && ! kill -0 "$DOCKERD_PID" 2>/dev/null && ! dockerd_alive; then
            if [ "${gone:-0}" = 1 ]; then
                tail -n 30 "$DOCKERD_LOG" >&2 || true
                die "dockerd exited during start-up; see $DOCKERD_LOG (last lines above)"
            fi
            gone=1
        else
            gone=0
        fi
        # The daemon we were waiting for went away (or was a leftover): start our own.
        [ -z "$DOCKERD_PID" ] && ! dockerd_alive && start_dockerd
        if [ "$(date +%s)" -ge "$deadline" ]; then
            tail -n 30 "$DOCKERD_LOG" >&2 || true
            die "docker engine did not answer within ${ENGINE_WAIT} s; see $DOCKERD_LOG (last lines above)"
        fi
        sleep 0.5
    done
    say "docker engine up in $(since "$t") s (dockerd pid $(cat /var/run/docker.pid 2>/dev/null || echo '?'))"
fi
driver="$(docker info --format '{{.Driver}}' 2>/dev/null || true)"
[ "$driver" = "vfs" ] || say "note: the running engine uses storage driver '$driver', not vfs"

# --- 3. base image ------------------------------------------------------------------------------
if docker image inspect "$BASE_IMAGE" >/dev/null 2>&1; then
    say "base image $BASE_IMAGE present"
else
    mkdir -p "$CACHE_DIR"
    tarball="$CACHE_DIR/rootfs-$SUITE-minbase-$(printf '%s' "$INCLUDE" | tr ',' '_').tar"
    if [ -s "$tarball" ]; then
        say "base image $BASE_IMAGE absent; importing cached rootfs $tarball"
    else
        say "base image $BASE_IMAGE absent; debootstrap --variant=minbase $SUITE (1-3 minutes) ..."
        t=$(now)
        rootfs="$(mktemp -d "$CACHE_DIR/rootfs.XXXXXX")"
        trap 'rm -rf "$rootfs"' EXIT
        # mktemp makes the directory 0700, and it becomes the image's "/": without this, no
        # non-root user in any container could reach a single file.
        chmod 0755 "$rootfs"
        debootstrap --variant=minbase --include="$INCLUDE" "$SUITE" "$rootfs" \
            >"$CACHE_DIR/debootstrap.log" 2>&1 \
            || { tail -n 30 "$CACHE_DIR/debootstrap.log" >&2; die "debootstrap failed; see $CACHE_DIR/debootstrap.log"; }
        # What the official slim image also leaves out: package caches, lists, docs.
        rm -rf "$rootfs"/var/cache/apt/*.bin "$rootfs"/var/cache/apt/archives/*.deb \
            "$rootfs"/var/lib/apt/lists/* "$rootfs"/usr/share/doc/* "$rootfs"/usr/share/man/* \
            "$rootfs"/usr/share/info/* "$rootfs"/var/log/*.log "$rootfs"/tmp/* 2>/dev/null || true
        say "debootstrap done in $(since "$t") s"
        t=$(now)
        tar --numeric-owner -C "$rootfs" -cf "$tarball.part" . && mv "$tarball.part" "$tarball"
        rm -rf "$rootfs"
        trap - EXIT
        say "rootfs tarball $tarball ($(du -h "$tarball" | cut -f1)) in $(since "$t") s"
    fi
    t=$(now)
    docker import \
        --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
        --change 'CMD ["bash"]' \
        --message "debootstrap --variant=minbase --include=$INCLUDE $SUITE" \
        "$tarball" "$BASE_IMAGE" >/dev/null \
        || die "docker import of $tarball failed"
    say "imported $BASE_IMAGE in $(since "$t") s"
    if ! docker run --rm --network host --user 65534:65534 "$BASE_IMAGE" \
            python3 -c 'import venv, ensurepip' >/dev/null; then
        docker rmi "$BASE_IMAGE" >/dev/null 2>&1 || true
        rm -f "$tarball"
        die "the new $BASE_IMAGE cannot run python3 as a non-root user; removed it and $tarball"
    fi
    say "checked: $BASE_IMAGE runs python3 as a non-root user"
fi

if [ "$ENGINE_ONLY" = 1 ]; then
    say "engine and base image ready ($(since "$T_ALL") s in all)"
    exit 0
fi

# --- 4. build -----------------------------------------------------------------------------------
cd "$ROOT"
[ -f "$DOCKERFILE" ] || die "no Dockerfile at $ROOT/$DOCKERFILE"
made_ca=0
if [ -s "$HOST_CA" ]; then
    if ! cmp -s "$HOST_CA" .build-ca.pem 2>/dev/null; then
        cp "$HOST_CA" .build-ca.pem
    fi
    chmod 0644 .build-ca.pem
    made_ca=1
    say "build CA: $HOST_CA -> .build-ca.pem (gitignored; stays out of the final image)"
else
    rm -f .build-ca.pem
    say "no $HOST_CA; building without an extra CA"
fi
# The image has no git: the revision it was built from goes in as service/REVISION (gitignored),
# which service/buildinfo.py reads, so recordings and checkpoints made in the container say it.
made_rev=0
if [ ! -e service/REVISION ] && rev=$(git -C "$ROOT" rev-parse HEAD 2>/dev/null); then
    if [ -n "$(git -C "$ROOT" status --porcelain --untracked-files=no 2>/dev/null)" ]; then rev="$rev+dirty"; fi
    echo "$rev" > service/REVISION
    made_rev=1
    say "revision $rev -> service/REVISION (for the image)"
fi
# Leave neither the CA nor the revision file in the work tree afterwards, whatever happens.
trap '[ $made_ca = 1 ] && rm -f "$ROOT/.build-ca.pem"; [ $made_rev = 1 ] && rm -f "$ROOT/service/REVISION"; true' EXIT

# Tag the build stage too, so that pruning below keeps its cached dependency layer.
last="${IMAGE##*/}"
if [ "$last" != "${last%:*}" ]; then repo="${IMAGE%:*}"; else repo="$IMAGE"; fi
stages=()
grep -qiE '^FROM[[:space:]].*[[:space:]]AS[[:space:]]+build[[:space:]]*$' "$DOCKERFILE" \
    && stages+=("--target build -t $repo:build-stage")
stages+=("-t $IMAGE")
t=$(now)
for stage in "${stages[@]}"; do
    say "docker build --network host --force-rm $stage -f $DOCKERFILE ${BUILD_ARGS[*]:-}."
    SECONDS=0
    # shellcheck disable=SC2086  # $stage is split on purpose
    docker build --network host --force-rm $stage -f "$DOCKERFILE" \
            ${BUILD_ARGS[@]+"${BUILD_ARGS[@]}"} . 2>&1 \
        | while IFS= read -r line; do
            case "$line" in
                Step\ *) printf '[%4ds] %s\n' "$SECONDS" "$line" ;;
                *) printf '%s\n' "$line" ;;
            esac
        done \
        || die "docker build $stage failed"
    say "docker build $stage: $SECONDS s"
done
say "built $IMAGE in $(since "$t") s ($(since "$T_ALL") s in all)"
# Drop this project's superseded images (vfs keeps a full filesystem copy per layer).
docker image prune -f --filter "label=org.opencontainers.image.title=bearing-slam" >/dev/null || true
say "docker data: $(du -sh /var/lib/docker 2>/dev/null | cut -f1) in /var/lib/docker"
say "run it with: docker run --rm --network host $IMAGE"
