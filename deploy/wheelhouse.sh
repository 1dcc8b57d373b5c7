#!/usr/bin/env bash
# The wheelhouse of an offline image build: wheels of resEMS (its twin FMU binary compiled
# here) and of every dependency, in deploy/wheelhouse/. Run it where a package index is
# reachable, on Linux x86_64 with CPython 3.11 and a glibc no newer than the image's
# (Debian bookworm: 2.36); then carry the repository with its wheelhouse to the site and
#   deploy/build-image.sh --base localhost/resems-python:3.11 --offline
#
# Usage: deploy/wheelhouse.sh        (PYTHON=... picks the interpreter; default .venv's, else python3)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(dirname "$here")"
py="${PYTHON:-}"
if [ -z "$py" ]; then
  if [ -x "$root/.venv/bin/python" ]; then py="$root/.venv/bin/python"; else py=python3; fi
fi
ver=$("$py" -c 'import sys; print("%d.%d" % sys.version_info[:2])')
[ "$ver" = 3.11 ] || { echo "$py is Python $ver; the image's is 3.11" >&2; exit 1; }
rm -f "$here"/wheelhouse/*.whl
start=$(date +%s)
"$py" -m pip wheel --quiet --wheel-dir "$here/wheelhouse" "$root" 2> >(grep -v "is ignored: it is neither a file nor a directory" >&2)
n=$(ls "$here"/wheelhouse/*.whl | wc -l)
echo "deploy/wheelhouse: $n wheels, $(du -sh "$here/wheelhouse" | cut -f1), in $(( $(date +%s) - start )) s"
