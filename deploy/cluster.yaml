# Ray cluster launcher config for on-prem machines you can SSH into (provider: local):
#   ray up deploy/cluster.yaml          (run from the repo root: file_mounts copies "." to every node)
#   ray dashboard deploy/cluster.yaml   (SSH port-forward: the head's 127.0.0.1:8265 -> http://127.0.0.1:8265 here)
#   deploy/submit.sh --address http://127.0.0.1:8265 --run-dir /shared/runs/quickstart   (while forwarding)
#   ray down deploy/cluster.yaml
#
# NOT VERIFIED here (no machines to SSH into): parsed and checked against Ray's own schema by
# tests/integration/test_deploy.py (ray.autoscaler._private.util.prepare_config + validate_config).
#
# Token authentication stays ON: `auth_mode: token` makes `ray up` ship THIS machine's token (RAY_AUTH_TOKEN, else
# the file RAY_AUTH_TOKEN_PATH, else ~/.ray/auth_token, created if none exists) to ~/.ray/auth_token on the head,
# which ships it to the workers, and sets RAY_AUTH_MODE=token in every node's start commands. Your local Ray
# clients (ray job submit, deploy/submit.sh) then hold the same token.
#
# Replace HEAD_IP, WORKER_IP_*, SSH_USER and the key path. Every node needs python3.11, SSH + rsync access, and
# the same path for the run dir if workers write to it (e.g. an NFS mount at /shared).
cluster_name: tdagger

auth_mode: token

provider:
  type: local
  head_ip: HEAD_IP
  worker_ips: [WORKER_IP_1, WORKER_IP_2]

auth:
  ssh_user: SSH_USER
  ssh_private_key: ~/.ssh/id_ed25519

# Defaults to len(worker_ips) for the local provider; every listed worker is started.
max_workers: 2
upscaling_speed: 1.0
idle_timeout_minutes: 5

# The repo, without its venv, runs or caches (each node builds its own venv with scripts/setup.sh).
file_mounts:
  ~/tdagger_dist: .
rsync_exclude:
  - .venv
  - .git
  - runs
  - wandb
  - "**/__pycache__"
  - "*.egg-info"
  - .pytest_cache
  - .mypy_cache
  - .ruff_cache
  - .hypothesis
cluster_synced_files: []
file_mounts_sync_continuously: false

initialization_commands: []

# Idempotent: a venv in ~/tdagger_dist/.venv, torch CPU, the package (editable) and, on Debian 12 with root, a
# Vulkan driver for ManiSkill. The same as `make setup` on this machine.
setup_commands:
  - cd ~/tdagger_dist && bash scripts/setup.sh
head_setup_commands: []
worker_setup_commands: []

# Ray from the venv, with the venv first on PATH so job entrypoints find `tdagger`. The dashboard (and job API)
# binds to 127.0.0.1 only: reach it through `ray dashboard deploy/cluster.yaml`. `ray stop` is the launcher's
# usual first step on a machine given to this cluster; it stops every Ray process on that machine.
head_start_ray_commands:
  - ~/tdagger_dist/.venv/bin/ray stop
  - >-
    export PATH=$HOME/tdagger_dist/.venv/bin:$PATH RAY_AUTH_MODE=token && ulimit -n 65536;
    ray start --head --port=6379 --dashboard-host=127.0.0.1 --dashboard-port=8265
    --autoscaling-config=~/ray_bootstrap_config.yaml --disable-usage-stats
worker_start_ray_commands:
  - ~/tdagger_dist/.venv/bin/ray stop
  - >-
    export PATH=$HOME/tdagger_dist/.venv/bin:$PATH RAY_AUTH_MODE=token && ulimit -n 65536;
    ray start --address=$RAY_HEAD_IP:6379 --disable-usage-stats
