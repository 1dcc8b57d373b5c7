#!/usr/bin/env bash
# Base images for resEMS without a container registry (air-gapped sites, or machines that
# cannot pull python:3.11-slim and postgres:16-alpine), built from Debian packages only:
#
#   1. debootstrap --variant=minbase bookworm against the Debian mirror apt already uses,
#      then `podman import` of that root file system:           localhost/resems-debian:bookworm
#   2. Debian's python3 (3.11 on bookworm) with venv and the runtime libraries on top:
#                                                                localhost/resems-python:3.11
#   3. Debian's postgresql-15 with an entrypoint that honours the postgres image's
#      POSTGRES_USER / POSTGRES_PASSWORD / POSTGRES_DB:          localhost/resems-postgres:15
#
# Then build the resEMS image on the first and run compose with the second:
#   deploy/build-image.sh --base localhost/resems-python:3.11
#   EMS_POSTGRES_IMAGE=localhost/resems-postgres:15 podman-compose up -d
#
# Steps 2 and 3 run apt-get inside a container (Debian's packages, reached as the host
# reaches them). A site without any network runs this script where a mirror is reachable and
# carries the images over with `podman save` / `podman load`.
#
# Usage: deploy/base-images.sh [--mirror URL] [--force]     (root; needs debootstrap, podman)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
export CONTAINERS_CONF="${CONTAINERS_CONF:-$here/containers.conf}"

mirror=""
force=0
while [ $# -gt 0 ]; do
  case "$1" in
    --mirror) mirror="$2"; shift 2 ;;
    --force) force=1; shift ;;
    -h|--help) awk 'NR > 1 && /^#/ { sub(/^# ?/, ""); print; next } NR > 1 { exit }' "$0"; exit 0 ;;
    *) echo "unknown argument: $1" >&2; exit 2 ;;
  esac
done

for tool in podman debootstrap; do
  command -v "$tool" >/dev/null || { echo "$tool is missing: apt-get install -y podman runc debootstrap" >&2; exit 1; }
done
[ "$(id -u)" -eq 0 ] || { echo "debootstrap needs root" >&2; exit 1; }

# The mirror apt uses (deb822 .sources or a one-line .list), unless given.
if [ -z "$mirror" ]; then
  mirror=$(grep -hsE '^URIs:' /etc/apt/sources.list.d/debian.sources | awk '{print $2; exit}')
  [ -n "$mirror" ] || mirror=$(grep -hsE '^deb\s+\S*debian\S*\s+bookworm\s' /etc/apt/sources.list /etc/apt/sources.list.d/*.list \
                                | awk '{print $2; exit}')
  mirror="${mirror:-http://deb.debian.org/debian}"
fi

exists() { podman image exists "$1" && [ "$force" -eq 0 ]; }

if exists localhost/resems-debian:bookworm; then
  echo "resems-debian:bookworm exists (--force rebuilds)"
else
  root=$(mktemp -d /var/tmp/resems-rootfs.XXXXXX)
  trap 'rm -rf "$root"' EXIT
  echo "debootstrap bookworm from $mirror"
  debootstrap --variant=minbase bookworm "$root" "$mirror" >"$root.log" 2>&1 \
    || { tail -20 "$root.log" >&2; exit 1; }
  rm -f "$root.log"
  # the same sources inside as here: bookworm, its updates and security
  sec="${mirror%/debian}/debian-security"
  cat >"$root/etc/apt/sources.list" <<SOURCES
deb $mirror bookworm main
deb $mirror bookworm-updates main
deb $sec bookworm-security main
SOURCES
  # keep images small: no apt caches, no docs, no man pages
  cat >"$root/etc/dpkg/dpkg.cfg.d/01-resems-nodoc" <<'NODOC'
path-exclude /usr/share/doc/*
path-include /usr/share/doc/*/copyright
path-exclude /usr/share/man/*
path-exclude /usr/share/info/*
path-exclude /usr/share/locale/*
NODOC
  echo 'APT::Install-Recommends "false"; APT::Install-Suggests "false";' \
    >"$root/etc/apt/apt.conf.d/01-resems-norecommends"
  rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/* "$root"/usr/share/doc/* \
         "$root"/usr/share/man/* "$root"/usr/share/locale/*
  tar -C "$root" -c . | podman import \
    --change 'CMD ["/bin/bash"]' --change 'ENV LANG=C.UTF-8' \
    - localhost/resems-debian:bookworm >/dev/null
  rm -rf "$root"; trap - EXIT
  echo "built localhost/resems-debian:bookworm"
fi

for img in python postgres; do
  tag=$([ "$img" = python ] && echo 3.11 || echo 15)
  if exists "localhost/resems-$img:$tag"; then
    echo "resems-$img:$tag exists (--force rebuilds)"
    continue
  fi
  podman build --pull=never -q -f "$here/base/$img.Containerfile" -t "localhost/resems-$img:$tag" "$here/base" >/dev/null
  echo "built localhost/resems-$img:$tag"
done
podman images --format '{{.Repository}}:{{.Tag}} {{.Size}}' | grep -E 'resems-(debian|python|postgres)'
