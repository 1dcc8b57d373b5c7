#!/usr/bin/env bash
# The compose stack with TLS and file secrets (issue 28): docker-compose.yml with
# docker-compose.tls.yml (certificates of `ems certs init`) and docker-compose.tokens.yml (the
# token store of `ems token create`) on top. Checks, each printed with its result:
#
#   * every service healthy by its own compose health check (HTTPS, the typed client);
#   * from the host, every published port speaks HTTPS with a certificate the CA signed for
#     localhost; a client without the CA is refused (certificate verify failed) and plain
#     HTTP gets no answer;
#   * readiness as `ems status` asks it, over HTTPS with a `read`-scoped token only: /ready of
#     every service 200; without a token 401; a write with the read token 403;
#   * no token or password in any container's environment (/proc/1/environ): only *_FILE
#     names; the secrets are files under /run/secrets/;
#   * a short `ems run` (or with --study the quick study) through the orchestrator container,
#     which reaches the services by https:// service names.
#
#   deploy/compose-tls-smoke.sh [--build] [--study] [--days N] [--ports N] [--keep]
#
#   --build        build the images first (deploy/base-images.sh, deploy/build-image.sh)
#   --study        the quick study instead of one short run (10-20 min on two cores)
#   --days N       the short run's evaluated days (default 1; S0, no warm-up)
#   --ports N      host ports N..N+4: datastore, estimator, twin, controller, ui (default 18801)
#   --project NAME compose project (default resems-tls)
#   --keep         leave the stack running (default: down -v and the secrets removed)
#
# The certificates and the token store are made with the resEMS image itself (`ems certs
# init`, `ems token create`, as the containers' uid 10001), so the host needs no resEMS
# install, only python3 for the checks. The CA's private key is moved out of the directory
# the containers mount. Needs root (podman as root) or docker. Exit 0 if every check passed.
# The pytest wrapper: EMS_COMPOSE_TESTS=1 pytest -m compose tests/compose/test_compose_tls.py
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(dirname "$here")"
export CONTAINERS_CONF="${CONTAINERS_CONF:-$here/containers.conf}"

build=0; study=0; days=1; port0=18801; project=resems-tls; keep=0
while [ $# -gt 0 ]; do
  case "$1" in
    --build) build=1; shift ;;
    --study) study=1; shift ;;
    --days) days="$2"; shift 2 ;;
    --ports) port0="$2"; shift 2 ;;
    --project) project="$2"; shift 2 ;;
    --keep) keep=1; shift ;;
    -h|--help) awk 'NR > 1 && /^#/ { sub(/^# ?/, ""); print; next } NR > 1 { exit }' "$0"; exit 0 ;;
    *) echo "unknown argument: $1" >&2; exit 2 ;;
  esac
done
SERVICES=(postgres datastore estimator twin controller ui)
EMS_SERVICES=(datastore estimator twin controller ui)
t_start=$(date +%s)
say() { printf '[%4ds] %s\n' "$(( $(date +%s) - t_start ))" "$*"; }
fail() { say "FAIL: $*"; exit 1; }

if command -v podman >/dev/null; then
  engine=podman
  command -v podman-compose >/dev/null || { echo "podman-compose is missing: apt-get install -y podman-compose" >&2; exit 3; }
elif docker compose version >/dev/null 2>&1; then
  engine=docker
else
  echo "no podman and no docker compose: apt-get install -y podman podman-compose runc debootstrap" >&2
  exit 3
fi
files=(-f "$root/docker-compose.yml" -f "$root/docker-compose.tls.yml" -f "$root/docker-compose.tokens.yml")
if [ "$engine" = podman ]; then
  compose=(podman-compose --no-ansi -p "$project" "${files[@]}")
else
  compose=(docker compose -p "$project" "${files[@]}")
fi

# --- images -----------------------------------------------------------------------------
base=localhost/resems-python:3.11; pg_image=localhost/resems-postgres:15
if [ "$build" -eq 1 ]; then
  "$here/base-images.sh"
  "$here/build-image.sh" --base "$base"
fi
$engine image inspect "$pg_image" >/dev/null 2>&1 || pg_image=postgres:16-alpine
for img in resems:latest "$pg_image"; do
  $engine image inspect "$img" >/dev/null 2>&1 || fail "no image $img: run with --build"
done
export EMS_IMAGE=resems:latest EMS_POSTGRES_IMAGE="$pg_image" EMS_BASE_IMAGE="$base"

# --- secrets and certificates (files only) ----------------------------------------------
work=$(mktemp -d "/tmp/$project.XXXXXX")
chmod 700 "$work"
export EMS_SECRETS_DIR="$work/secrets" EMS_TLS_DIR="$work/certs"
mkdir -p "$EMS_SECRETS_DIR" "$EMS_TLS_DIR" "$work/ca-private" "$work/logs"
logs="$work/logs"
python3 -c "import secrets; print(secrets.token_urlsafe(32))" >"$EMS_SECRETS_DIR/api_token"
python3 -c "import secrets; print(secrets.token_urlsafe(24))" >"$EMS_SECRETS_DIR/db_password"
chmod 0644 "$EMS_SECRETS_DIR/api_token" "$EMS_SECRETS_DIR/db_password"
# the containers' uid 10001 writes the certificates and the store (0600, its own)
chown 10001 "$EMS_SECRETS_DIR" "$EMS_TLS_DIR"
as_ems() { $engine run --rm --network none --user 10001 "$@"; }
as_ems -v "$EMS_TLS_DIR:/certs" resems:latest certs init --dir /certs >"$logs/certs.log" 2>&1 \
  || { cat "$logs/certs.log"; fail "ems certs init"; }
mv "$EMS_TLS_DIR/ca.key" "$work/ca-private/"   # no container needs to sign anything
read_token=$(as_ems -v "$EMS_SECRETS_DIR:/s" -e EMS_TOKEN_STORE_FILE=/s/ems-tokens.json \
             resems:latest token create dash --scope read 2>"$logs/token.log") \
  || { cat "$logs/token.log"; fail "ems token create"; }
chmod 0755 "$EMS_SECRETS_DIR"   # the files keep their own modes (the store's are 0600)
say "secrets in $EMS_SECRETS_DIR: $(cd "$EMS_SECRETS_DIR" && ls | tr '\n' ' ');" \
    "certificates in $EMS_TLS_DIR: $(cd "$EMS_TLS_DIR" && ls | tr '\n' ' ')"

export EMS_DATASTORE_PORT=$port0 EMS_ESTIMATOR_PORT=$(( port0 + 1 ))
export EMS_TWIN_PORT=$(( port0 + 2 )) EMS_CONTROLLER_PORT=$(( port0 + 3 )) EMS_UI_PORT=$(( port0 + 4 ))
ports="datastore=$EMS_DATASTORE_PORT,estimator=$EMS_ESTIMATOR_PORT,twin=$EMS_TWIN_PORT"
ports+=",controller=$EMS_CONTROLLER_PORT,ui=$EMS_UI_PORT"

ctr() {   # podman-compose names a container p_s_1, docker compose p-s-1
  local n
  for n in "${project}_$1_1" "${project}-$1-1"; do
    if $engine container inspect "$n" >/dev/null 2>&1; then echo "$n"; return; fi
  done
  return 1
}
healthy() {
  local c; c=$(ctr "$1") || return 1
  if [ "$engine" = podman ]; then
    podman healthcheck run "$c" >/dev/null 2>&1   # podman without systemd runs none by itself
  else
    [ "$(docker inspect -f '{{.State.Health.Status}}' "$c")" = healthy ]
  fi
}
cleanup() {
  if [ "$keep" -eq 0 ]; then
    "${compose[@]}" down -v >"$logs/down.log" 2>&1 || true
    rm -rf "$work"
  else
    say "kept: the stack ($project) and $work"
  fi
}
"${compose[@]}" down -v >/dev/null 2>&1 || true
trap cleanup EXIT

# --- up, healthy ------------------------------------------------------------------------
say "up: ${SERVICES[*]} (TLS, file secrets) on 127.0.0.1:$port0-$(( port0 + 4 ))"
t_up=$(date +%s)
if [ "$engine" = podman ]; then
  "${compose[@]}" up -d --no-build "${SERVICES[@]}" >"$logs/up.log" 2>&1 || { cat "$logs/up.log"; fail "up"; }
else
  "${compose[@]}" up -d --wait "${SERVICES[@]}" >"$logs/up.log" 2>&1 || { cat "$logs/up.log"; fail "up"; }
fi
t_started=$(( $(date +%s) - t_up ))
deadline=$(( $(date +%s) + 300 ))
for s in "${SERVICES[@]}"; do
  until healthy "$s"; do
    if [ "$(date +%s)" -ge "$deadline" ]; then
      $engine logs --tail 30 "$(ctr "$s")" 2>&1 | sed 's/^/  | /'
      fail "$s not healthy within 300 s"
    fi
    sleep 2
  done
done
t_healthy=$(( $(date +%s) - t_up ))
say "all healthy ${t_healthy} s after up (containers started after ${t_started} s)"

# --- TLS and scopes from the host -------------------------------------------------------
python3 - "$ports" "$EMS_TLS_DIR/ca.crt" "$read_token" <<'PY' || fail "TLS or scope checks"
import http.client, json, socket, ssl, sys, urllib.error, urllib.request

ports = dict(p.split("=") for p in sys.argv[1].split(","))
ca, read_token = sys.argv[2], sys.argv[3]
trusted = ssl.create_default_context(cafile=ca)
no_ca = ssl.create_default_context()          # the system's trust store only


def get(url, ctx, token=None, method="GET"):
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    if method == "POST":
        headers["Content-Type"] = "application/json"
    req = urllib.request.Request(url, method=method, data=b"{}" if method == "POST" else None,
                                 headers=headers)
    try:
        with urllib.request.urlopen(req, context=ctx, timeout=10) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()


bad = []
for name, port in ports.items():
    base = f"https://localhost:{port}"
    status, body = get(f"{base}/health", trusted)
    line = [f"{name}: /health {status}"]
    bad += [f"{name} health {status}"] * (status != 200)
    try:
        get(f"{base}/health", no_ca)
        bad.append(f"{name} answered a client without the CA")
    except urllib.error.URLError as e:
        ok = isinstance(e.reason, ssl.SSLCertVerificationError)
        line.append("without the CA: refused (certificate verify failed: "
                    f"{e.reason.verify_message})" if ok else f"without the CA: {e.reason}")
        bad += [f"{name} no-CA: {e.reason}"] * (not ok)
    try:
        c = http.client.HTTPConnection("127.0.0.1", int(port), timeout=5)
        c.request("GET", "/health")
        bad.append(f"{name} answered plain HTTP: {c.getresponse().status}")
    except (http.client.HTTPException, OSError) as e:
        line.append(f"plain HTTP: no answer ({type(e).__name__})")
    # what `ems status` asks: /ready with the token it is given, here a read-only one
    r_status, r_body = get(f"{base}/ready", trusted, read_token)
    anon, _ = get(f"{base}/ready", trusted)
    line.append(f"/ready read token {r_status}, no token {anon}")
    bad += [f"{name} ready(read) {r_status}: {r_body[:200]!r}"] * (r_status != 200)
    bad += [f"{name} ready(anonymous) {anon}"] * (anon != 401)
    print("  " + "; ".join(line))
# a write with the read token: refused for its scope
status, body = get(f"https://localhost:{ports['datastore']}/runs", trusted, read_token, "POST")
print(f"  datastore: POST /runs with the read token -> {status} "
      f"{json.loads(body).get('title', '') if body.startswith(b'{') else ''}")
bad += [f"write with read token {status}"] * (status != 403)
for b in bad:
    print("  BAD:", b)
sys.exit(1 if bad else 0)
PY
say "TLS: HTTPS with the CA on every port, refused without it; readiness with a read token"

# --- no secret in an environment --------------------------------------------------------
leaks=0
for s in "${EMS_SERVICES[@]}" postgres; do
  env_file="$logs/$s.environ"
  # as the user pid 1 runs as (PostgreSQL's entrypoint drops root): root without
  # CAP_SYS_PTRACE may not read another user's environ
  uid1=$($engine exec "$(ctr "$s")" stat -c %u /proc/1)
  $engine exec --user "$uid1" "$(ctr "$s")" cat /proc/1/environ | tr '\0' '\n' >"$env_file"
  for secret in api_token db_password; do
    if grep -qF "$(cat "$EMS_SECRETS_DIR/$secret")" "$env_file"; then
      say "  $s: the $secret is in its environment"; leaks=1
    fi
  done
  if grep -qF "$read_token" "$env_file"; then say "  $s: the read token is in its environment"; leaks=1; fi
  if grep -E '^[A-Z_]*(TOKEN|PASSWORD|SECRET|KEY)[A-Z_]*=' "$env_file" | grep -vE '_FILE='; then
    say "  $s: a secret-named variable that is not a *_FILE"; leaks=1
  fi
  say "  $s /proc/1/environ: $(grep -cE '^[A-Z]' "$env_file") variables;" \
      "secret ones: $(grep -oE '^[A-Z_]*(TOKEN|PASSWORD|KEY)[A-Z_]*_FILE=[^ ]*' "$env_file" | tr '\n' ' ')"
done
[ "$leaks" -eq 0 ] || fail "a secret in a container's environment"

# --- a run through the orchestrator container -------------------------------------------
if [ "$study" -eq 1 ]; then
  what=(study --quick)
else
  what=(run --scenario S0 --days "$days" --warmup-days 0)
fi
say "orchestrator: ems ${what[*]} (https:// service URLs inside the stack)"
t_run=$(date +%s)
rc=0
if [ "$engine" = podman ]; then
  "${compose[@]}" run --rm -T --no-deps orchestrator "${what[@]}" >"$logs/run.log" 2>&1 || rc=$?
else
  "${compose[@]}" --profile study run --rm -T --no-deps orchestrator "${what[@]}" \
    >"$logs/run.log" 2>&1 || rc=$?
fi
t_run=$(( $(date +%s) - t_run ))
tail -n 15 "$logs/run.log" | sed 's/^/  | /'
[ "$rc" -eq 0 ] || fail "ems ${what[*]} exited with $rc"
# the stack's services did the run: none started inside the orchestrator container, and the
# stack's datastore (asked over HTTPS with the read token) holds it, every step stored
if grep -q "started the services for this command" "$logs/run.log"; then
  fail "the orchestrator started services of its own instead of using the stack's"
fi
python3 - "$EMS_DATASTORE_PORT" "$EMS_TLS_DIR/ca.crt" "$read_token" <<'PY' || fail "the run is not in the stack's datastore"
import json, ssl, sys, urllib.request
port, ca, token = sys.argv[1:]
req = urllib.request.Request(f"https://localhost:{port}/runs",
                             headers={"Authorization": f"Bearer {token}"})
with urllib.request.urlopen(req, context=ssl.create_default_context(cafile=ca), timeout=10) as r:
    runs = json.load(r)
for run in runs:
    print(f"  stack datastore: run {run['run_id']} status {run.get('status')} "
          f"last step {run.get('last_step')}")
sys.exit(0 if runs and all(r.get("status") == "finished" for r in runs) else 1)
PY
say "ems ${what[*]} finished in $t_run s"
printf '{"compose_tls_smoke": {"up_to_started_s": %d, "up_to_healthy_s": %d, "run": "%s", "run_s": %d}}\n' \
  "$t_started" "$t_healthy" "ems ${what[*]}" "$t_run"
say "PASS"
