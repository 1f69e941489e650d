#!/usr/bin/env bash
# Builds a minimal Debian bookworm base image from Debian's own packages, for machines that
# reach a Debian mirror but no container registry:
#
#   debootstrap --variant=minbase bookworm DIR MIRROR   then   tar -C DIR -c . | docker import
#
# Usage: deploy/base-image.sh [TAG]            (default TAG: capsule-base:bookworm)
# Environment: DEBIAN_MIRROR (default http://deb.debian.org/debian), KEEP_ROOTFS=1 keeps the
# directory it built in (printed). Needs root, debootstrap and a running docker daemon.
# deploy/Dockerfile then uses it with `--build-arg BASE=capsule-base:bookworm`.
set -euo pipefail

tag=${1:-capsule-base:bookworm}
mirror=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
suite=bookworm

die() { echo "base-image: $*" >&2; exit 1; }
[ "$(id -u)" = 0 ] || die "debootstrap needs root"
command -v debootstrap >/dev/null || die "debootstrap is missing (apt-get install debootstrap)"
command -v docker >/dev/null || die "docker is missing (apt-get install docker.io)"
docker info >/dev/null 2>&1 || die "no docker daemon answers (start one: dockerd --bridge=none)"

root=$(mktemp -d /tmp/capsule-rootfs.XXXXXX)
cleanup() {
    if [ "${KEEP_ROOTFS:-0}" = 1 ]; then
        echo "base-image: root filesystem kept in $root"
    else
        rm -rf "$root"
    fi
}
trap cleanup EXIT

start=$(date +%s)
echo "base-image: debootstrap --variant=minbase $suite into $root from $mirror"
debootstrap --variant=minbase "$suite" "$root" "$mirror" >"$root.log" 2>&1 \
    || { tail -20 "$root.log" >&2; rm -f "$root.log"; die "debootstrap failed"; }
rm -f "$root.log"

# What a container base needs and a bootstrap leaves behind: no package caches or lists, the
# mirror as the only apt source, no machine identity. The image then carries only the
# bootstrap's packages (useradd comes with passwd, which minbase installs as required).
echo "deb $mirror $suite main" >"$root/etc/apt/sources.list"
rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/* "$root"/tmp/* "$root"/var/tmp/*
: >"$root/etc/machine-id"
[ -x "$root/usr/sbin/useradd" ] || die "the bootstrap has no useradd (deploy/Dockerfile needs it)"

tar --numeric-owner -C "$root" -c . \
    | docker import \
        --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
        --change 'CMD ["/bin/bash"]' \
        --message "debootstrap --variant=minbase $suite ($mirror)" \
        - "$tag" >/dev/null

size=$(docker image inspect --format '{{.Size}}' "$tag")
echo "base-image: $tag imported, $((size / 1024 / 1024)) MiB, in $(($(date +%s) - start)) s"
