#!/usr/bin/env bash
# Build the resEMS image (the Dockerfile at the repository's root) with podman, or docker
# where podman is absent.
#
#   deploy/build-image.sh                                        # FROM python:3.11-slim (a registry)
#   deploy/build-image.sh --base localhost/resems-python:3.11    # FROM deploy/base-images.sh's image
#   deploy/build-image.sh --base localhost/resems-python:3.11 --offline
#                                    # no network at all: from deploy/wheelhouse/ (deploy/wheelhouse.sh),
#                                    # built with --network none; the base must carry libgomp1
#
# Options: --tag NAME (default resems:latest), --no-cache. pip inside the build gets the CA
# bundle pip uses here (PIP_CERT, else `pip config list`'s cert), mounted read-only (podman).
# Prints the build time and the image's size.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(dirname "$here")"
export CONTAINERS_CONF="${CONTAINERS_CONF:-$here/containers.conf}"

base="python:3.11-slim"
tag="resems:latest"
offline=0
extra=()
while [ $# -gt 0 ]; do
  case "$1" in
    --base) base="$2"; shift 2 ;;
    --tag) tag="$2"; shift 2 ;;
    --offline) offline=1; shift ;;
    --no-cache) extra+=(--no-cache); shift ;;
    -h|--help) awk 'NR > 1 && /^#/ { sub(/^# ?/, ""); print; next } NR > 1 { exit }' "$0"; exit 0 ;;
    *) echo "unknown argument: $1" >&2; exit 2 ;;
  esac
done

if command -v podman >/dev/null; then
  engine=podman
elif command -v docker >/dev/null; then
  engine=docker
else
  echo "neither podman nor docker: apt-get install -y podman podman-compose runc" >&2
  exit 1
fi

if [ "$offline" -eq 1 ] && ! ls "$here"/wheelhouse/resems-*.whl >/dev/null 2>&1; then
  echo "no resems wheel in deploy/wheelhouse: run deploy/wheelhouse.sh first" >&2
  exit 1
fi

args=(build -f "$root/Dockerfile" -t "$tag" --build-arg "BASE_IMAGE=$base" --build-arg "OFFLINE=$offline")
case "$base" in
  localhost/*) [ "$engine" = podman ] && args+=(--pull=never) ;;
esac
# offline: no network in the build at all, which shows nothing is fetched
[ "$offline" -eq 1 ] && args+=(--network none)
if [ "$engine" = podman ]; then
  # a local base image is never pulled; the CA bundle pip trusts here, for pip in the build
  ca="${PIP_CERT:-}"
  if [ -z "$ca" ] && command -v pip >/dev/null; then
    ca=$(pip config list 2>/dev/null | sed -nE "s/^(global|:env:)\.cert='(.*)'$/\2/p" | head -1)
  fi
  if [ "$offline" -eq 0 ] && [ -n "$ca" ] && [ -f "$ca" ]; then
    args+=(-v "$ca:/run/resems-ca.crt:ro" --build-arg PIP_CERT=/run/resems-ca.crt)
  fi
  # an online build leaves the wheelhouse's wheels out of the build context
  if [ "$offline" -eq 0 ]; then
    ignore=$(mktemp)
    trap 'rm -f "$ignore"' EXIT
    { cat "$root/.dockerignore"; echo 'deploy/wheelhouse/*.whl'; } >"$ignore"
    args+=(--ignorefile "$ignore")
  fi
fi
args+=("${extra[@]}" "$root")

start=$(date +%s)
"$engine" "${args[@]}"
took=$(( $(date +%s) - start ))
size=$("$engine" image inspect "$tag" --format '{{.Size}}')
echo "built $tag FROM $base$([ "$offline" -eq 1 ] && echo ' (offline, from the wheelhouse)') in $took s;" \
  "image size $(( size / 1000000 )) MB"
