#!/usr/bin/env bash
# End-to-end smoke run of the compose stack (issue 14): the stack comes up healthy, the quick
# study runs in it against PostgreSQL, one service container is killed with SIGKILL mid-run and
# brought back by its restart policy, the study completes with every step once, its tables
# equal the published reference report (docs/study-quick) to every printed digit, and the
# operator's page (the ui service) lists the study's report.
#
#   deploy/compose-smoke.sh [--build] [--offline] [--install]      (takes ~10-20 min)
#
#   --build            build the images first: deploy/base-images.sh where the base is a
#                      localhost/resems-* image, then deploy/build-image.sh
#   --offline          with --build: the image from deploy/wheelhouse/ with no package index
#                      (run deploy/wheelhouse.sh first)
#   --install          as root, apt-get install podman podman-compose runc debootstrap if absent
#   --base IMAGE       the resEMS image's base (default localhost/resems-python:3.11 if it
#                      exists or --build, else python:3.11-slim)
#   --postgres IMAGE   (default localhost/resems-postgres:15 likewise, else postgres:16-alpine)
#   --kill SERVICE     the service killed mid-run (default twin; "none": no fault)
#   --kill-at STEP     kill once a run has stored this many steps (default 300)
#   --ports N          host ports N..N+4 for datastore, estimator, twin, controller, ui (default 18701)
#   --project NAME     compose project name (default resems-smoke)
#   --out DIR          where the study's report is copied (default /tmp/<project>-report)
#   --reference DIR    the tables to equal (default docs/study-quick; "none": no comparison)
#   --keep             leave the stack running (default: down -v at the end)
#   -f FILE            a compose file merged over docker-compose.yml (repeatable), e.g. one
#                      that sets the datastore's EMS_DATABASE_URL to "" (SQLite in /data)
#
# podman (with podman-compose) is used where present, else docker compose. Exit code 0 if
# every check passed. The pytest wrapper: EMS_COMPOSE_TESTS=1 pytest -m compose tests/compose
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(dirname "$here")"
export CONTAINERS_CONF="${CONTAINERS_CONF:-$here/containers.conf}"

build=0; offline=0; install=0; keep=0
base=""; pg_image=""; kill_service=twin; kill_at=300; port0=18701
project=resems-smoke; out=""; reference="$root/docs/study-quick"
files=(-f "$root/docker-compose.yml")
while [ $# -gt 0 ]; do
  case "$1" in
    --build) build=1; shift ;;
    --offline) offline=1; shift ;;
    --install) install=1; shift ;;
    --base) base="$2"; shift 2 ;;
    --postgres) pg_image="$2"; shift 2 ;;
    --kill) kill_service="$2"; shift 2 ;;
    --kill-at) kill_at="$2"; shift 2 ;;
    --ports) port0="$2"; shift 2 ;;
    --project) project="$2"; shift 2 ;;
    --out) out="$2"; shift 2 ;;
    --reference) reference="$2"; shift 2 ;;
    --keep) keep=1; shift ;;
    -f) files+=(-f "$(realpath "$2")"); shift 2 ;;
    -h|--help) awk 'NR > 1 && /^#/ { sub(/^# ?/, ""); print; next } NR > 1 { exit }' "$0"; exit 0 ;;
    *) echo "unknown argument: $1" >&2; exit 2 ;;
  esac
done
out="${out:-/tmp/$project-report}"
SERVICES=(postgres datastore estimator twin controller ui)
t_start=$(date +%s)
say() { printf '[%4ds] %s\n' "$(( $(date +%s) - t_start ))" "$*"; }
fail() { say "FAIL: $*"; exit 1; }

# --- tools ------------------------------------------------------------------------------
if ! command -v podman >/dev/null && ! docker compose version >/dev/null 2>&1; then
  if [ "$install" -eq 1 ] && [ "$(id -u)" -eq 0 ]; then
    apt-get install -y podman podman-compose runc debootstrap
  else
    echo "no podman and no docker compose: apt-get install -y podman podman-compose runc debootstrap" \
         "(or run this script as root with --install)" >&2
    exit 3
  fi
fi
if command -v podman >/dev/null; then
  engine=podman
  command -v podman-compose >/dev/null || { echo "podman-compose is missing: apt-get install -y podman-compose" >&2; exit 3; }
  compose=(podman-compose --no-ansi -p "$project" "${files[@]}")
else
  engine=docker
  compose=(docker compose -p "$project" "${files[@]}")
fi
if [ -z "$base" ]; then
  if [ "$build" -eq 1 ] || $engine image exists localhost/resems-python:3.11 2>/dev/null \
     || $engine image inspect localhost/resems-python:3.11 >/dev/null 2>&1; then
    base=localhost/resems-python:3.11
  else
    base=python:3.11-slim
  fi
fi
if [ -z "$pg_image" ]; then
  case "$base" in
    localhost/resems-*) pg_image=localhost/resems-postgres:15 ;;
    *) pg_image=postgres:16-alpine ;;
  esac
fi

# --- images -----------------------------------------------------------------------------
if [ "$build" -eq 1 ]; then
  case "$base$pg_image" in
    *localhost/resems-*) "$here/base-images.sh" ;;
  esac
  if [ "$offline" -eq 1 ]; then "$here/build-image.sh" --base "$base" --offline
  else "$here/build-image.sh" --base "$base"; fi
fi
for img in resems:latest "$pg_image"; do
  $engine image inspect "$img" >/dev/null 2>&1 \
    || fail "no image $img: run with --build (or deploy/base-images.sh, deploy/build-image.sh)"
done
say "images: resems:latest $(( $($engine image inspect resems:latest --format '{{.Size}}') / 1000000 )) MB," \
    "$pg_image $(( $($engine image inspect "$pg_image" --format '{{.Size}}') / 1000000 )) MB; $engine"

# --- the stack --------------------------------------------------------------------------
EMS_API_TOKEN=$(python3 -c "import secrets; print(secrets.token_urlsafe(32))")
# the stack's secrets are files (compose `secrets:`): readable by the containers' uid 10001,
# in a directory only this user can enter
EMS_SECRETS_DIR=$(mktemp -d "/tmp/$project-secrets.XXXXXX")
export EMS_SECRETS_DIR
printf '%s\n' "$EMS_API_TOKEN" >"$EMS_SECRETS_DIR/api_token"
python3 -c "import secrets; print(secrets.token_urlsafe(24))" >"$EMS_SECRETS_DIR/db_password"
chmod 0644 "$EMS_SECRETS_DIR/api_token" "$EMS_SECRETS_DIR/db_password"
export EMS_IMAGE=resems:latest EMS_POSTGRES_IMAGE="$pg_image" EMS_BASE_IMAGE="$base"
export EMS_DATASTORE_PORT=$port0 EMS_ESTIMATOR_PORT=$(( port0 + 1 ))
export EMS_TWIN_PORT=$(( port0 + 2 )) EMS_CONTROLLER_PORT=$(( port0 + 3 )) EMS_UI_PORT=$(( port0 + 4 ))
declare -A ports=([datastore]=$EMS_DATASTORE_PORT [estimator]=$EMS_ESTIMATOR_PORT
                  [twin]=$EMS_TWIN_PORT [controller]=$EMS_CONTROLLER_PORT [ui]=$EMS_UI_PORT)
logs="$out.logs"
mkdir -p "$logs"

ctr() {   # the container of a service: podman-compose names it p_s_1, docker compose p-s-1
  local n
  for n in "${project}_$1_1" "${project}-$1-1"; do
    if $engine container inspect "$n" >/dev/null 2>&1; then echo "$n"; return; fi
  done
  return 1
}
healthy() {   # the service's own compose health check passes now
  local c; c=$(ctr "$1") || return 1
  if [ "$engine" = podman ]; then
    podman healthcheck run "$c" >/dev/null 2>&1
  else
    [ "$(docker inspect -f '{{.State.Health.Status}}' "$c")" = healthy ]
  fi
}
wait_healthy() {   # wait_healthy TIMEOUT_S SERVICE...
  local deadline=$(( $(date +%s) + $1 )) s; shift
  for s in "$@"; do
    until healthy "$s"; do
      [ "$(date +%s)" -lt "$deadline" ] || return 1
      sleep 1
    done
  done
}
cleanup() {
  if [ "$keep" -eq 0 ]; then
    "${compose[@]}" down -v >"$logs/down.log" 2>&1 || true
    $engine rm -f "${project}_orchestrator_smoke" >/dev/null 2>&1 || true
    rm -rf "$EMS_SECRETS_DIR"
  fi
}
"${compose[@]}" down -v >"$logs/down-before.log" 2>&1 || true
trap cleanup EXIT

say "up: ${SERVICES[*]} on 127.0.0.1:$port0-$(( port0 + 4 ))"
t_up=$(date +%s)
if [ "$engine" = podman ]; then
  # podman-compose 1.0 starts in dependency order but does not wait for health and knows
  # no profiles: name the services (not the orchestrator) and wait for their checks here
  "${compose[@]}" up -d --no-build "${SERVICES[@]}" >"$logs/up.log" 2>&1 || { cat "$logs/up.log"; fail "up"; }
else
  "${compose[@]}" up -d --wait "${SERVICES[@]}" \
    >"$logs/up.log" 2>&1 || { cat "$logs/up.log"; fail "up"; }
fi
wait_healthy 300 "${SERVICES[@]}" || { "${compose[@]}" ps; fail "not all healthy within 300 s"; }
t_healthy=$(( $(date +%s) - t_up ))
say "all healthy ${t_healthy} s after up (the compose health checks)"
for s in datastore estimator twin controller ui; do
  python3 - "${ports[$s]}" "$s" <<'PY' || fail "$s: /health on the host's port"
import json, sys, urllib.request
port, name = sys.argv[1:]
with urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=5) as r:
    body = json.load(r)
print(f"  {name}: 127.0.0.1:{port}/health -> {r.status} {json.dumps(body)[:100]}")
PY
done

# --- the study, with a kill -9 ----------------------------------------------------------
say "study: ${compose[0]} run orchestrator study --quick (PostgreSQL in the stack)"
t_study=$(date +%s)
if [ "$engine" = podman ]; then
  "${compose[@]}" run --rm -T --no-deps --name "${project}_orchestrator_smoke" \
    orchestrator study --quick >"$logs/study.log" 2>&1 &
else
  "${compose[@]}" --profile study run --rm -T \
    --no-deps --name "${project}_orchestrator_smoke" orchestrator study --quick \
    >"$logs/study.log" 2>&1 &
fi
study_pid=$!

stored_steps() {   # the largest number of steps any run has stored (datastore, host port)
  # reads are authenticated (issue 28): asked with the stack's token
  python3 - "$EMS_DATASTORE_PORT" "$EMS_API_TOKEN" <<'PY' 2>/dev/null || echo 0
import json, sys, urllib.request
req = urllib.request.Request(f"http://127.0.0.1:{sys.argv[1]}/runs",
                             headers={"Authorization": f"Bearer {sys.argv[2]}"})
with urllib.request.urlopen(req, timeout=10) as r:
    runs = json.load(r)
print(max([(x.get("last_step") or -1) + 1 for x in runs] or [0]))
PY
}
kill_note="no fault injected"
if [ "$kill_service" != none ]; then
  until [ "$(stored_steps)" -ge "$kill_at" ]; do
    kill -0 "$study_pid" 2>/dev/null || break
    sleep 2
  done
  kill -0 "$study_pid" 2>/dev/null || fail "the study ended before $kill_service was killed"
  c=$(ctr "$kill_service")
  restarts0=$($engine inspect -f '{{.RestartCount}}' "$c")
  pid0=$($engine inspect -f '{{.State.Pid}}' "$c")
  steps_at_kill=$(stored_steps)
  kill -9 "$pid0"
  t_kill=$(date +%s)
  say "kill -9 $kill_service (pid $pid0 on the host) with $steps_at_kill steps stored in the furthest run"
  deadline=$(( t_kill + 180 ))
  until [ "$($engine inspect -f '{{.RestartCount}}' "$c")" -gt "$restarts0" ] \
        && [ "$($engine inspect -f '{{.State.Running}}' "$c")" = true ]; do
    [ "$(date +%s)" -lt "$deadline" ] || fail "$kill_service was not restarted by its restart policy"
    sleep 0.5
  done
  wait_healthy 180 "$kill_service" || fail "$kill_service restarted but not healthy"
  pid1=$($engine inspect -f '{{.State.Pid}}' "$c")
  kill_note="$kill_service killed (SIGKILL) at $steps_at_kill steps; restart policy"
  kill_note+=" $($engine inspect -f '{{.HostConfig.RestartPolicy.Name}}' "$c"): restarts"
  kill_note+=" $restarts0 -> $($engine inspect -f '{{.RestartCount}}' "$c"), pid $pid0 -> $pid1,"
  kill_note+=" healthy again after $(( $(date +%s) - t_kill )) s"
  say "$kill_note"
fi
rc=0; wait "$study_pid" || rc=$?
t_study=$(( $(date +%s) - t_study ))
tail -n 25 "$logs/study.log" | sed 's/^/  | /'
[ "$rc" -eq 0 ] || fail "the study exited with $rc (log: $logs/study.log)"
say "study finished in $t_study s"

# --- checks -----------------------------------------------------------------------------
rm -rf "$out"; mkdir -p "$out"
$engine cp "$(ctr datastore):/data/reports/study-quick/." "$out" || fail "copying the report out"
say "report copied to $out"
# the operator's page reads the same /data volume: the study's report is one of its studies
python3 - "$EMS_UI_PORT" "$EMS_API_TOKEN" <<'PY' || fail "ui: the page or the study report"
import json, sys, urllib.request
port, token = sys.argv[1:]
with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10) as r:
    assert r.status == 200 and "text/html" in r.headers["content-type"], r.headers
req = urllib.request.Request(f"http://127.0.0.1:{port}/api/studies",
                             headers={"Authorization": f"Bearer {token}"})
with urllib.request.urlopen(req, timeout=10) as r:
    studies = [s["study"] for s in json.load(r)]
assert "study-quick" in studies, studies
print(f"  ui: the page and the studies {studies} at 127.0.0.1:{port}")
PY
if [ "$reference" != none ] && [ -f "$reference/wall_time.json" ]; then
  expected=$(python3 -c "import json,sys; print(json.dumps(json.load(open(sys.argv[1]))['steps']))" \
             "$reference/wall_time.json")
else
  expected=$(python3 -c "import json,sys; print(json.dumps(json.load(open(sys.argv[1]))['steps']))" \
             "$out/wall_time.json")
fi
say "every step once (datastore, read in the datastore's container):"
$engine exec -i "$(ctr datastore)" python - "$expected" <"$here/check_steps.py" | sed 's/^/  /' \
  || fail "runs with missing or repeated steps"
[ "${PIPESTATUS[0]}" -eq 0 ] || fail "runs with missing or repeated steps"
if [ "$reference" != none ]; then
  say "tables against $reference:"
  python3 "$here/compare_tables.py" "$reference" "$out" | sed 's/^/  /'
  [ "${PIPESTATUS[0]}" -eq 0 ] || fail "the tables differ from $reference"
fi
python3 - "$out/wall_time.json" "$t_healthy" "$t_study" "$kill_note" <<'PY'
import json, sys
wall = json.load(open(sys.argv[1]))
print(json.dumps({"compose_smoke": {"up_to_healthy_s": int(sys.argv[2]),
                                    "study_command_s": int(sys.argv[3]),
                                    "study_runs_wall_s": round(wall["wall_time_s"], 1),
                                    "workers": wall["workers"],
                                    "fault": sys.argv[4]}}, indent=1))
PY
say "PASS"
