#!/usr/bin/env bash
# A local multi-process Ray cluster on this machine, token authentication ON:
#   deploy/local_cluster.sh up       a head (`ray start --head`, dashboard on 127.0.0.1) + NUM_WORKERS worker raylets
#   deploy/local_cluster.sh status   is it running; processes, `ray status`
#   deploy/local_cluster.sh down     stop THIS cluster only (every process under its --temp-dir), never `ray stop`
#   deploy/local_cluster.sh nodes    node id and raylet temp dir of every live node
#   deploy/local_cluster.sh kill-node NODE_ID   SIGKILL one worker node (its raylet and all under it), as if its
#                                    machine died: a fault drill (node ids: `ray list nodes`, or placement.jsonl)
#
# Settings (environment):
#   VENV=<repo>/.venv        the venv whose ray starts the cluster; its bin/ leads the nodes' PATH, so jobs find
#                            `tdagger` and `python` there
#   RAY_TMPDIR=/tmp/tdagger-ray  the cluster's --temp-dir (sessions, logs, sockets); keep it short (unix sockets)
#   RAY_PORT=6379            GCS port of the head
#   DASHBOARD_PORT=8265      dashboard and job API, bound to DASHBOARD_HOST=127.0.0.1
#   RAY_CLIENT_PORT=10001    Ray Client server (ray://) on the head
#   DASHBOARD_AGENT_PORT=0   head's dashboard agent HTTP port (0: any free port; Ray's own default is 52365)
#   NUM_CPUS=                CPUs the head advertises (empty: all cores; 0 keeps collectors off the head)
#   HEAD_RESOURCES=          custom resources of the head as JSON, e.g. '{"tdagger_head": 1}' for a campaign's
#                            resources.central=resource:tdagger_head (empty: none)
#   NUM_WORKERS=0            extra worker raylets on this machine, WORKER_CPUS=1 CPU each
#   OBJECT_STORE_MB=         object store size per node (empty: Ray's default, 30% of RAM)
# Token authentication (the installed Ray 2.61 defaults to RAY_AUTH_MODE=token; this script insists on it): the token is
# read from $RAY_AUTH_TOKEN, else the file $RAY_AUTH_TOKEN_PATH, else ~/.ray/auth_token; `up` creates the file when no
# source holds a token. Every client (`ray job submit`, `ray.init(address=...)`, HTTP) needs the same token.
set -euo pipefail

HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
REPO=$(cd "$HERE/.." && pwd)
VENV=${VENV:-$REPO/.venv}
RAY_TMPDIR=${RAY_TMPDIR:-/tmp/tdagger-ray}
RAY_PORT=${RAY_PORT:-6379}
DASHBOARD_HOST=${DASHBOARD_HOST:-127.0.0.1}
DASHBOARD_PORT=${DASHBOARD_PORT:-8265}
RAY_CLIENT_PORT=${RAY_CLIENT_PORT:-10001}
DASHBOARD_AGENT_PORT=${DASHBOARD_AGENT_PORT:-0}
NUM_CPUS=${NUM_CPUS:-}
HEAD_RESOURCES=${HEAD_RESOURCES:-}
NUM_WORKERS=${NUM_WORKERS:-0}
WORKER_CPUS=${WORKER_CPUS:-1}
OBJECT_STORE_MB=${OBJECT_STORE_MB:-}
JOBS_API_TIMEOUT=${JOBS_API_TIMEOUT:-90}
USER_AUTH_MODE=${RAY_AUTH_MODE:-}

log() { printf '[local_cluster] %s\n' "$*"; }
die() { printf '[local_cluster] error: %s\n' "$*" >&2; exit 1; }
usage() {
  cat >&2 <<'USAGE'
usage: deploy/local_cluster.sh up|down|status|nodes|kill-node NODE_ID
  settings via environment: VENV RAY_TMPDIR RAY_PORT DASHBOARD_HOST DASHBOARD_PORT RAY_CLIENT_PORT
  DASHBOARD_AGENT_PORT NUM_CPUS HEAD_RESOURCES NUM_WORKERS WORKER_CPUS OBJECT_STORE_MB (see the header)
USAGE
}
bad() { printf '[local_cluster] error: %s\n' "$*" >&2; usage; exit 2; }

is_uint() { [[ $1 =~ ^[0-9]+$ ]]; }
check_settings() {
  local name
  for name in RAY_PORT DASHBOARD_PORT RAY_CLIENT_PORT DASHBOARD_AGENT_PORT NUM_WORKERS WORKER_CPUS JOBS_API_TIMEOUT; do
    is_uint "${!name}" || bad "$name must be a non-negative integer, got '${!name}'"
  done
  for name in NUM_CPUS OBJECT_STORE_MB; do
    [ -z "${!name}" ] || is_uint "${!name}" || bad "$name must be empty or a non-negative integer, got '${!name}'"
  done
  [[ $RAY_TMPDIR == /* ]] || bad "RAY_TMPDIR must be an absolute path, got '$RAY_TMPDIR'"
  [ -x "$VENV/bin/ray" ] || die "no $VENV/bin/ray: run 'make setup' (or set VENV)"
}
check_auth_mode() {
  # Authentication is never turned off here: refuse a shell that exported RAY_AUTH_MODE=disabled.
  if [ -n "$USER_AUTH_MODE" ] && [ "$USER_AUTH_MODE" != token ]; then
    bad "RAY_AUTH_MODE='$USER_AUTH_MODE': this cluster always runs with token authentication (unset it or use 'token')"
  fi
}

# The nodes inherit this environment: the venv first on PATH (job entrypoints run `tdagger`/`python` from it),
# token authentication explicitly on.
export PATH="$VENV/bin:$PATH"
export RAY_AUTH_MODE=token
PY="$VENV/bin/python"
RAY="$VENV/bin/ray"
procs() { "$PY" "$HERE/cluster_procs.py" "$@"; }

running() { procs status --temp-dir "$RAY_TMPDIR" >/dev/null; }
STATE="$RAY_TMPDIR/tdagger-cluster.env"  # what `up` used, for `status` and deploy/submit.sh
write_state() {
  {
    printf 'DASHBOARD_HOST=%q\nDASHBOARD_PORT=%q\nRAY_PORT=%q\nRAY_CLIENT_PORT=%q\nNUM_WORKERS=%q\n' \
      "$DASHBOARD_HOST" "$DASHBOARD_PORT" "$RAY_PORT" "$RAY_CLIENT_PORT" "$NUM_WORKERS"
    printf 'GCS_ADDRESS=%q\n' "$(gcs_address)"
  } >"$STATE"
}
load_state() {  # the running cluster's own settings win over this shell's
  # shellcheck disable=SC1090
  [ -f "$STATE" ] && . "$STATE"
  return 0
}
gcs_address() { cat "$RAY_TMPDIR/ray_current_cluster" 2>/dev/null || true; }

# Where the token comes from, by Ray's precedence (it is never printed).
token_source() {
  if [ -n "${RAY_AUTH_TOKEN:-}" ]; then echo "the RAY_AUTH_TOKEN environment variable"
  elif [ -n "${RAY_AUTH_TOKEN_PATH:-}" ]; then echo "the file RAY_AUTH_TOKEN_PATH=$RAY_AUTH_TOKEN_PATH"
  else echo "the file $HOME/.ray/auth_token"; fi
}

token_hint() {
  if [ -n "${RAY_AUTH_TOKEN:-}${RAY_AUTH_TOKEN_PATH:-}" ]; then
    echo "clients need the same variable exported."
  else
    echo "clients run by $(id -un) here find it by themselves."
  fi
}

ensure_token() {
  if "$RAY" get-auth-token >/dev/null 2>&1; then return 0; fi
  if [ -n "${RAY_AUTH_TOKEN:-}" ]; then die "RAY_AUTH_TOKEN is set but Ray cannot use it"; fi
  if [ -n "${RAY_AUTH_TOKEN_PATH:-}" ]; then
    # `ray get-auth-token --generate` only writes ~/.ray/auth_token: make the named file ourselves, private.
    [ -s "$RAY_AUTH_TOKEN_PATH" ] && die "RAY_AUTH_TOKEN_PATH=$RAY_AUTH_TOKEN_PATH holds a token Ray cannot read"
    log "token: creating $RAY_AUTH_TOKEN_PATH"
    mkdir -p "$(dirname "$RAY_AUTH_TOKEN_PATH")"
    (umask 077 && "$PY" -c 'import secrets; print(secrets.token_hex(32), end="")' >"$RAY_AUTH_TOKEN_PATH")
  else
    log "token: none found, generating ~/.ray/auth_token"
    "$RAY" get-auth-token --generate >/dev/null
  fi
  "$RAY" get-auth-token >/dev/null 2>&1 || die "still no usable authentication token"
}

port_free() {  # host port -> exit 0 if it can be bound now
  "$PY" - "$1" "$2" <<'PY'
import socket, sys
s = socket.socket()
s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as servers do: TIME_WAIT leftovers don't count
try:
    s.bind((sys.argv[1], int(sys.argv[2])))
except OSError:
    sys.exit(1)
finally:
    s.close()
PY
}

print_info() {
  local address url="http://$DASHBOARD_HOST:$DASHBOARD_PORT"
  address=$(gcs_address)
  cat <<INFO
[local_cluster] dashboard:   $url   (browser: paste the token when asked)
[local_cluster] jobs:        deploy/submit.sh, or RAY_API_SERVER_ADDRESS=$url ray job submit ...
[local_cluster] ray.init:    ray.init(address="$address")   (or export RAY_ADDRESS=$address)
[local_cluster] token:       read from $(token_source); $(token_hint)
[local_cluster]              elsewhere: export RAY_AUTH_TOKEN="\$($RAY get-auth-token)"
[local_cluster]              HTTP:      curl -H "Authorization: Bearer \$($RAY get-auth-token)" $url/api/jobs/
[local_cluster] temp dir:    $RAY_TMPDIR   (logs: $RAY_TMPDIR/session_latest/logs)
[local_cluster] stop:        RAY_TMPDIR=$RAY_TMPDIR deploy/local_cluster.sh down
INFO
}

cmd_up() {
  if running; then
    load_state
    log "already running (temp dir $RAY_TMPDIR, GCS $(gcs_address)); 'down' first to restart it"
    print_info
    return 0
  fi
  ensure_token
  port_free 0.0.0.0 "$RAY_PORT" || die "GCS port $RAY_PORT is in use (another Ray?): set RAY_PORT"
  port_free "$DASHBOARD_HOST" "$DASHBOARD_PORT" || die "dashboard port $DASHBOARD_PORT is in use: set DASHBOARD_PORT"
  port_free 0.0.0.0 "$RAY_CLIENT_PORT" || die "Ray Client port $RAY_CLIENT_PORT is in use: set RAY_CLIENT_PORT"
  mkdir -p "$RAY_TMPDIR"
  rm -f "$RAY_TMPDIR/ray_current_cluster" "$STATE"  # stale ones from a killed cluster

  local common=(--min-worker-port 0 --max-worker-port 0 --disable-usage-stats)
  [ -z "$OBJECT_STORE_MB" ] || common+=(--object-store-memory $((OBJECT_STORE_MB * 1024 * 1024)))
  local head=(--head --port "$RAY_PORT" --dashboard-host "$DASHBOARD_HOST" --dashboard-port "$DASHBOARD_PORT"
    --ray-client-server-port "$RAY_CLIENT_PORT" --dashboard-agent-listen-port "$DASHBOARD_AGENT_PORT")
  [ -z "$NUM_CPUS" ] || head+=(--num-cpus "$NUM_CPUS")
  [ -z "$HEAD_RESOURCES" ] || head+=(--resources "$HEAD_RESOURCES")

  log "starting the head (GCS port $RAY_PORT, dashboard $DASHBOARD_HOST:$DASHBOARD_PORT, temp dir $RAY_TMPDIR)"
  if ! "$RAY" start "${head[@]}" --temp-dir "$RAY_TMPDIR" "${common[@]}" >"$RAY_TMPDIR/ray-start-head.log" 2>&1; then
    tail -n 30 "$RAY_TMPDIR/ray-start-head.log" >&2
    procs stop --temp-dir "$RAY_TMPDIR" --grace 5 >/dev/null || true
    die "ray start --head failed (log: $RAY_TMPDIR/ray-start-head.log)"
  fi
  local address
  address=$(gcs_address)
  [ -n "$address" ] || die "the head started but wrote no $RAY_TMPDIR/ray_current_cluster"

  local i
  for ((i = 1; i <= NUM_WORKERS; i++)); do
    log "starting worker raylet $i/$NUM_WORKERS ($WORKER_CPUS CPU) -> $address"
    # Its own temp dir: raylets sharing a session dir on one machine also share runtime_resources/, and a
    # worker node unpacking the job's working_dir there replaces the directory the driver runs in.
    if ! "$RAY" start --address "$address" --num-cpus "$WORKER_CPUS" --dashboard-agent-listen-port 0 \
      --temp-dir "$RAY_TMPDIR/worker-$i" "${common[@]}" >"$RAY_TMPDIR/ray-start-worker-$i.log" 2>&1; then
      tail -n 30 "$RAY_TMPDIR/ray-start-worker-$i.log" >&2
      die "worker $i failed to start (log: $RAY_TMPDIR/ray-start-worker-$i.log); the head is still up: 'down' to stop"
    fi
  done

  log "waiting for the job API (authenticated request)"
  procs wait-jobs-api --address "http://$DASHBOARD_HOST:$DASHBOARD_PORT" --timeout "$JOBS_API_TIMEOUT" \
    || die "the job API is not answering; see $RAY_TMPDIR/session_latest/logs/dashboard.log"
  write_state
  log "up: $((NUM_WORKERS + 1)) node(s), GCS $address"
  print_info
}

cmd_status() {
  if ! running; then
    log "not running (temp dir $RAY_TMPDIR)"
    return 1
  fi
  load_state
  log "running: GCS $(gcs_address), temp dir $RAY_TMPDIR"
  procs status --temp-dir "$RAY_TMPDIR" | sed 's/^/[local_cluster] /'
  procs nodes --temp-dir "$RAY_TMPDIR" | sed 's/^/[local_cluster] node /'
  "$RAY" status --address "$(gcs_address)" || true
  print_info
}

cmd_down() {
  if ! running; then log "not running (temp dir $RAY_TMPDIR); removing any stray process of it"; fi
  procs stop --temp-dir "$RAY_TMPDIR" | sed 's/^/[local_cluster] /'
  rm -f "$RAY_TMPDIR/ray_current_cluster" "$STATE"
  log "down (logs kept in $RAY_TMPDIR)"
}

cmd_kill_node() {
  running || die "not running (temp dir $RAY_TMPDIR)"
  procs kill-node --temp-dir "$RAY_TMPDIR" --node-id "$1" | sed 's/^/[local_cluster] /'
}

if [ "${1:-}" = kill-node ]; then
  [ $# -eq 2 ] || bad "kill-node takes one node id, got '${*:2}'"
  [[ $2 =~ ^[0-9a-f]+$ ]] || bad "kill-node: '$2' is not a node id (hex)"
  check_settings
  cmd_kill_node "$2"
  exit 0
fi
[ $# -eq 1 ] || { [ $# -eq 0 ] && bad "missing command"; bad "expected one command, got '$*'"; }
case "$1" in
  up) check_settings; check_auth_mode; cmd_up ;;
  down) check_settings; cmd_down ;;
  status) check_settings; cmd_status ;;
  nodes) check_settings; running || die "not running (temp dir $RAY_TMPDIR)"; procs nodes --temp-dir "$RAY_TMPDIR" ;;
  -h | --help) usage; exit 0 ;;
  *) bad "unknown command '$1'" ;;
esac
