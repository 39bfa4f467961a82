#!/usr/bin/env bash
# Build a local stand-in for python:3.11-slim where no registry can be reached: Debian bookworm (minbase)
# with Debian's Python 3.11 and a virtual environment (pip, setuptools) first on PATH, so that `python` and
# `pip` are what the official image's are; trimmed the way the slim images are (no docs, man pages, locales,
# apt lists).
#
#   scripts/compose/standin-base.sh TAG            (needs root, debootstrap, and DOCKER_HOST or the default engine)
#
# The host's own CA certificates (/usr/local/share/ca-certificates/*.crt) are added to the trust store and pip
# is pointed at it: where egress goes through an inspecting proxy, pip in the images' build stages needs them.
# That is this machine's business; the Dockerfiles do not depend on it.
set -euo pipefail
tag=${1:?usage: standin-base.sh TAG}
mirror=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
root=$(mktemp -d /var/tmp/labpour-standin.XXXXXX)
trap 'rm -rf "$root"' EXIT

nice -n 10 debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates \
    bookworm "$root" "$mirror" >"$root.log" 2>&1 || { tail -20 "$root.log"; exit 1; }
rm -f "$root.log"

cp /usr/local/share/ca-certificates/*.crt "$root/usr/local/share/ca-certificates/" 2>/dev/null || true
cp /etc/resolv.conf "$root/etc/resolv.conf"
chroot "$root" update-ca-certificates >/dev/null 2>&1
chroot "$root" python3 -m venv /opt/python
chroot "$root" apt-get clean
# As Debian's own container images: apt keeps no package caches (an image layer would hold them).
printf '%s\n' 'DPkg::Post-Invoke { "rm -f /var/cache/apt/archives/*.deb /var/cache/apt/*.bin || true"; };' \
    'APT::Update::Post-Invoke { "rm -f /var/cache/apt/archives/*.deb /var/cache/apt/*.bin || true"; };' \
    'Dir::Cache::pkgcache ""; Dir::Cache::srcpkgcache "";' >"$root/etc/apt/apt.conf.d/docker-clean"
rm -rf "$root"/var/lib/apt/lists/* "$root"/var/cache/apt/* "$root"/usr/share/doc/* "$root"/usr/share/man/* \
       "$root"/usr/share/info/* "$root"/var/log/*.log "$root"/var/cache/debconf/*-old
find "$root/usr/share/locale" -mindepth 1 -maxdepth 1 ! -name 'locale.alias' -exec rm -rf {} +
: >"$root/etc/resolv.conf"
printf 'deb %s bookworm main\ndeb %s bookworm-updates main\ndeb http://deb.debian.org/debian-security bookworm-security main\n' \
    "$mirror" "$mirror" >"$root/etc/apt/sources.list"
rm -f "$root/etc/apt/sources.list.d/"*

tar -C "$root" -c . | docker import \
    --change 'ENV PATH=/opt/python/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
    --change 'ENV LANG=C.UTF-8' \
    --change 'ENV PIP_CERT=/etc/ssl/certs/ca-certificates.crt' \
    --change 'CMD ["python"]' \
    - "$tag" >/dev/null
echo "$tag"
