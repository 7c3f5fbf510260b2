#!/usr/bin/env bash
# Submit the TimelyDAgger campaign as a Ray job to a running cluster (deploy/local_cluster.sh up, or any other):
#   deploy/submit.sh [--run-dir /abs/dir] [--config configs/quickstart.yaml] [--set KEY=VALUE ...]
#   deploy/submit.sh [--no-wait] [--submission-id ID] [--address http://HOST:PORT] -- python my_check.py
# The repo is uploaded as the job's working dir (without .venv, runs/, .git, caches); the job runs
#   tdagger campaign --config CONFIG --run-dir RUN_DIR [--set ...]
# from that copy, with the nodes' own python (no pip install): the cluster must have been started from a venv
# holding the package (deploy/local_cluster.sh puts $VENV/bin first on the nodes' PATH).
# Without --no-wait, `ray job submit` streams the logs and exits 0 if the job SUCCEEDED, 1 if it failed.
#
# Environment: WANDB_MODE (default offline) is set in the job, with MS_SKIP_ASSET_DOWNLOAD_PROMPT=1 and
# HF_HUB_OFFLINE=1. The address defaults to $RAY_API_SERVER_ADDRESS, else http://127.0.0.1:$DASHBOARD_PORT, else
# the dashboard of the local cluster under $RAY_TMPDIR (default /tmp/tdagger-ray), else http://127.0.0.1:8265.
# The token: Ray's usual sources ($RAY_AUTH_TOKEN, the file $RAY_AUTH_TOKEN_PATH, ~/.ray/auth_token); it is sent
# as an HTTP header by `ray job submit`, never put in the job's runtime env (the dashboard shows that).
set -euo pipefail

HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
REPO=$(cd "$HERE/.." && pwd)
VENV=${VENV:-$REPO/.venv}
RAY_TMPDIR=${RAY_TMPDIR:-/tmp/tdagger-ray}
CONFIG=configs/quickstart.yaml
RUN_DIR=${RUN_DIR:-$REPO/runs/quickstart-cluster}
WANDB_MODE=${WANDB_MODE:-offline}
ADDRESS=${RAY_API_SERVER_ADDRESS:-}
SUBMISSION_ID=
NO_WAIT=
SETS=()
ENTRYPOINT=()
CAMPAIGN_OPTS=

usage() {
  cat >&2 <<'USAGE'
usage: deploy/submit.sh [--config PATH] [--run-dir ABS_DIR] [--set KEY=VALUE]... [--submission-id ID]
                        [--address http://HOST:PORT] [--no-wait] [-- ENTRYPOINT...]
  --config PATH       campaign YAML inside the repo (default configs/quickstart.yaml)
  --run-dir ABS_DIR   absolute run dir on the cluster's filesystem, outside the uploaded working dir
                      (default $RUN_DIR or <repo>/runs/quickstart-cluster)
  --set KEY=VALUE     campaign override, repeatable
  --submission-id ID  the job's id (default: Ray makes one up)
  --address URL       the job API (dashboard) address
  --no-wait           submit and return; then `ray job logs -f ID`, `ray job status ID`
  -- ENTRYPOINT...    run this command instead of `tdagger campaign ...`
USAGE
}
bad() { printf '[submit] error: %s\n' "$*" >&2; usage; exit 2; }
die() { printf '[submit] error: %s\n' "$*" >&2; exit 1; }
need_value() { [ $# -ge 2 ] && [ -n "$2" ] && [[ $2 != --* ]] || bad "$1 needs a value"; }

while [ $# -gt 0 ]; do
  case "$1" in
    --config) need_value "$@"; CONFIG=$2; CAMPAIGN_OPTS=1; shift 2 ;;
    --run-dir) need_value "$@"; RUN_DIR=$2; CAMPAIGN_OPTS=1; shift 2 ;;
    --set)
      need_value "$@"
      [[ $2 == ?*=* ]] || bad "--set expects KEY=VALUE, got '$2'"
      SETS+=(--set "$2"); CAMPAIGN_OPTS=1; shift 2 ;;
    --submission-id) need_value "$@"; SUBMISSION_ID=$2; shift 2 ;;
    --address) need_value "$@"; ADDRESS=$2; shift 2 ;;
    --no-wait) NO_WAIT=1; shift ;;
    -h | --help) usage; exit 0 ;;
    --) shift; [ $# -gt 0 ] || bad "'--' must be followed by an entrypoint command"; ENTRYPOINT=("$@"); break ;;
    *) bad "unknown argument '$1'" ;;
  esac
done

if [ ${#ENTRYPOINT[@]} -gt 0 ] && [ -n "$CAMPAIGN_OPTS" ]; then
  bad "--config/--run-dir/--set only apply to the default campaign entrypoint, not to '-- ${ENTRYPOINT[*]}'"
fi
if [ -n "${RAY_AUTH_MODE:-}" ] && [ "$RAY_AUTH_MODE" != token ]; then
  bad "RAY_AUTH_MODE='$RAY_AUTH_MODE': the cluster runs with token authentication (unset it or use 'token')"
fi
export RAY_AUTH_MODE=token
[ -x "$VENV/bin/ray" ] || die "no $VENV/bin/ray: run 'make setup' (or set VENV)"
RAY="$VENV/bin/ray"

if [ -z "$ADDRESS" ]; then
  if [ -n "${DASHBOARD_PORT:-}" ]; then
    ADDRESS="http://${DASHBOARD_HOST:-127.0.0.1}:$DASHBOARD_PORT"
  elif [ -f "$RAY_TMPDIR/tdagger-cluster.env" ]; then
    ADDRESS=$(
      # shellcheck disable=SC1091
      . "$RAY_TMPDIR/tdagger-cluster.env" && echo "http://$DASHBOARD_HOST:$DASHBOARD_PORT"
    )
  else
    ADDRESS=http://127.0.0.1:8265
  fi
fi
[[ $ADDRESS == http://* || $ADDRESS == https://* ]] || bad "--address must be an http(s):// URL, got '$ADDRESS'"

if [ ${#ENTRYPOINT[@]} -eq 0 ]; then
  # The working dir is a temporary copy of the repo: results must go to an absolute path outside it.
  [[ $RUN_DIR == /* ]] || bad "--run-dir must be an absolute path (outside the uploaded working dir), got '$RUN_DIR'"
  [[ $CONFIG == /* ]] || [ -f "$REPO/$CONFIG" ] || bad "no config '$CONFIG' in $REPO"
  ENTRYPOINT=(tdagger campaign --config "$CONFIG" --run-dir "$RUN_DIR" "${SETS[@]}")
fi

"$RAY" get-auth-token >/dev/null 2>&1 || die "no Ray auth token here: copy the head's token" \
  "(\`ray get-auth-token\` there) to ~/.ray/auth_token, or export RAY_AUTH_TOKEN or RAY_AUTH_TOKEN_PATH"

RUNTIME_ENV=$("$VENV/bin/python" - "$WANDB_MODE" <<'PY'
import json, sys
print(json.dumps({
    "excludes": [".venv", ".git", "runs", "wandb", "__pycache__", "*.egg-info", ".pytest_cache", ".mypy_cache",
                 ".ruff_cache", ".hypothesis"],
    "env_vars": {
        "MS_SKIP_ASSET_DOWNLOAD_PROMPT": "1",
        "HF_HUB_OFFLINE": "1",
        "WANDB_MODE": sys.argv[1],
    },
}))
PY
)

args=(job submit --address "$ADDRESS" --working-dir "$REPO" --runtime-env-json "$RUNTIME_ENV")
[ -z "$SUBMISSION_ID" ] || args+=(--submission-id "$SUBMISSION_ID")
[ -z "$NO_WAIT" ] || args+=(--no-wait)
printf '[submit] %s -> %s\n' "${ENTRYPOINT[*]}" "$ADDRESS"
exec "$RAY" "${args[@]}" -- "${ENTRYPOINT[@]}"
