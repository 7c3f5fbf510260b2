"""deploy/: the YAML files parse and carry the right fields (fast); a real local cluster runs a submitted job.

The cluster test starts `deploy/local_cluster.sh up` (a head and one worker raylet, token auth on) in its own
temp dir, on free ports, with its own token file, so it never touches another Ray instance of the machine (an
embedded `ray.init()` of a concurrent test run), and it always stops exactly that cluster again.
"""

from __future__ import annotations

import importlib.util
import json
import os
import secrets
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import ray
import yaml

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy"
VENV = Path(sys.prefix)  # the tests run with the venv's python, the one the scripts use


def _load_cluster_procs():
    spec = importlib.util.spec_from_file_location("cluster_procs", DEPLOY / "cluster_procs.py")
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


cluster_procs = _load_cluster_procs()


# --------------------------------------------------------------------------------------------- fast: the files


def test_scripts_are_valid_bash():
    for name in ("local_cluster.sh", "submit.sh"):
        script = DEPLOY / name
        assert os.access(script, os.X_OK), f"{name} is not executable"
        subprocess.run(["bash", "-n", str(script)], check=True)


def test_cluster_yaml_passes_rays_own_schema():
    from ray.autoscaler._private.commands import _ships_local_auth_token
    from ray.autoscaler._private.util import prepare_config, validate_config

    raw = yaml.safe_load((DEPLOY / "cluster.yaml").read_text())
    assert raw["provider"]["type"] == "local"
    assert raw["auth_mode"] == "token"
    config = prepare_config(raw)  # what `ray up` does before validating: the local provider's node type
    validate_config(config)  # ray-schema.json + Ray's own consistency checks
    assert _ships_local_auth_token(config), "`ray up` would not ship the auth token"

    setup = " ".join(config["setup_commands"])
    assert "bash scripts/setup.sh" in setup
    head = " ".join(config["head_start_ray_commands"])
    assert "--dashboard-host=127.0.0.1" in head and "--head" in head
    assert "RAY_AUTH_MODE=token" in head
    worker = " ".join(config["worker_start_ray_commands"])
    assert "--address=$RAY_HEAD_IP:6379" in worker
    everything = json.dumps(config)
    assert "disabled" not in everything and "pip install" not in everything
    for excluded in (".venv", "runs", ".git"):
        assert excluded in config["rsync_exclude"]


def test_cluster_yaml_schema_check_is_not_vacuous():
    from ray.autoscaler._private.util import prepare_config, validate_config

    raw = yaml.safe_load((DEPLOY / "cluster.yaml").read_text())
    with pytest.raises(Exception, match="auth_mode|enum|not one of"):
        validate_config(prepare_config({**raw, "auth_mode": "sometimes"}))
    with pytest.raises(Exception, match="Additional properties|not_a_field"):
        validate_config(prepare_config({**raw, "not_a_field": 1}))


def _rayjob_documents() -> tuple[dict, dict]:
    docs = [d for d in yaml.safe_load_all((DEPLOY / "rayjob.yaml").read_text()) if d]
    kinds = {d["kind"]: d for d in docs}
    assert set(kinds) == {"RayJob", "PersistentVolumeClaim"}
    return kinds["RayJob"], kinds["PersistentVolumeClaim"]


def test_rayjob_manifest_fields():
    job, pvc = _rayjob_documents()
    assert job["apiVersion"] == "ray.io/v1"
    spec = job["spec"]
    assert spec["entrypoint"].startswith("tdagger campaign --config configs/quickstart.yaml")
    assert "--run-dir /data/runs/quickstart" in spec["entrypoint"]
    runtime_env = yaml.safe_load(spec["runtimeEnvYAML"])
    assert "pip" not in runtime_env and "conda" not in runtime_env
    assert runtime_env["env_vars"]["WANDB_MODE"] == "offline"
    assert runtime_env["env_vars"]["MS_SKIP_ASSET_DOWNLOAD_PROMPT"] == "1"
    assert runtime_env["env_vars"]["HF_HUB_OFFLINE"] == "1"

    cluster = spec["rayClusterSpec"]
    assert cluster["rayVersion"] == "2.61.0" == ray.__version__
    assert cluster["authOptions"]["mode"] == "token"
    pods = [cluster["headGroupSpec"]["template"]["spec"]]
    assert cluster["workerGroupSpecs"], "no worker group"
    for group in cluster["workerGroupSpecs"]:
        assert group["replicas"] >= 1 and group["groupName"]
        pods.append(group["template"]["spec"])
    claim = pvc["metadata"]["name"]
    assert "ReadWriteMany" in pvc["spec"]["accessModes"]
    for pod in pods:
        volumes = {v["name"]: v for v in pod["volumes"]}
        (container,) = pod["containers"]
        assert container["image"]
        assert {"cpu", "memory"} <= set(container["resources"]["requests"])
        env = {e["name"]: e.get("value") for e in container["env"]}
        assert env["WANDB_MODE"] == "offline"
        (mount,) = [m for m in container["volumeMounts"] if m["mountPath"] == "/data"]
        assert volumes[mount["name"]]["persistentVolumeClaim"]["claimName"] == claim


def test_scripts_reject_bad_arguments_with_exit_2(tmp_path):
    env = _isolated_env(tmp_path / "ray", {})
    cases = [
        (["local_cluster.sh"], "missing command"),
        (["local_cluster.sh", "sideways"], "sideways"),
        (["local_cluster.sh", "up", "extra"], "up extra"),
        (["submit.sh", "--run-dir", "relative/dir"], "relative/dir"),
        (["submit.sh", "--set", "no_equals_sign"], "no_equals_sign"),
        (["submit.sh", "--wat"], "--wat"),
        (["submit.sh", "--run-dir", "/x", "--", "python", "-c", "1"], "only apply to the default campaign"),
        (["submit.sh", "--config", "configs/absent.yaml"], "configs/absent.yaml"),
    ]
    for args, needle in cases:
        proc = subprocess.run([str(DEPLOY / args[0]), *args[1:]], env=env, capture_output=True, text=True)
        assert proc.returncode == 2, (args, proc.stdout, proc.stderr)
        assert needle in proc.stderr and "usage:" in proc.stderr, (args, proc.stderr)
    for key, value in (("RAY_PORT", "http"), ("NUM_WORKERS", "-1")):
        proc = _run(["up"], {**env, key: value})
        assert proc.returncode == 2 and value in proc.stderr, proc.stderr


def test_up_refuses_to_disable_auth(tmp_path):
    env = _isolated_env(tmp_path / "ray", {"RAY_AUTH_MODE": "disabled"})
    try:
        proc = _run(["up"], env)
        assert proc.returncode == 2, proc.stdout + proc.stderr
        assert "token authentication" in proc.stderr
        assert not cluster_procs.cluster_processes(Path(env["RAY_TMPDIR"]))
    finally:  # should anything have started, stop exactly it
        _run(["down"], env)


# ---------------------------------------------------------------------------------- slow: a real local cluster


def _free_port() -> int:
    # The kernel's ephemeral range (32768+) is clear of Ray's default worker ports 10002-19999.
    with socket.socket() as s:
        s.bind(("", 0))
        return s.getsockname()[1]


def _isolated_env(temp_dir: Path, extra: dict[str, str]) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("RAY_", "DASHBOARD_"))}
    env.update(
        VENV=str(VENV),
        RAY_TMPDIR=str(temp_dir),
        RAY_AUTH_TOKEN_PATH=str(temp_dir.parent / "auth_token"),  # this test's own token, not ~/.ray/auth_token
        RAY_PORT=str(_free_port()),
        DASHBOARD_PORT=str(_free_port()),
        RAY_CLIENT_PORT=str(_free_port()),
    )
    env.update(extra)
    return env


def _run(args: list[str], env: dict[str, str], timeout: float = 240) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(DEPLOY / "local_cluster.sh"), *args], env=env, capture_output=True, text=True, timeout=timeout
    )


@dataclass
class LocalCluster:
    env: dict[str, str]
    temp_dir: Path
    dashboard: str
    up_seconds: float
    pids: set[int]

    def token(self) -> str:
        return Path(self.env["RAY_AUTH_TOKEN_PATH"]).read_text().strip()


@pytest.fixture
def local_cluster() -> Iterator[LocalCluster]:
    # A short path: Ray's unix sockets live under it (108-byte limit).
    root = Path(tempfile.mkdtemp(prefix="tdr-", dir="/tmp"))
    temp_dir = root / "ray"
    env = _isolated_env(
        temp_dir,
        {"NUM_CPUS": "1", "NUM_WORKERS": "1", "WORKER_CPUS": "1", "OBJECT_STORE_MB": "256", "WANDB_MODE": "disabled"},
    )
    pids: set[int] = set()
    try:
        start = time.monotonic()
        proc = _run(["up"], env)
        up_seconds = time.monotonic() - start
        assert proc.returncode == 0, proc.stdout + proc.stderr
        assert "up: 2 node(s)" in proc.stdout, proc.stdout
        pids = {p.pid for p in cluster_procs.cluster_processes(temp_dir)}
        assert len(pids) > 10, pids  # gcs, raylets, dashboard and its modules, agents...
        dashboard = f"http://127.0.0.1:{env['DASHBOARD_PORT']}"
        assert f"dashboard:   {dashboard}" in proc.stdout
        yield LocalCluster(env, temp_dir, dashboard, up_seconds, pids)
    finally:
        down = _run(["down"], env, timeout=120)
        left = cluster_procs.cluster_processes(temp_dir)
        survivors = [pid for pid in pids if _alive(pid)]
        shutil.rmtree(root, ignore_errors=True)
        assert down.returncode == 0, down.stdout + down.stderr
        assert not left, f"processes of the cluster left behind: {[p.pid for p in left]}"
        assert not survivors, f"cluster processes still alive after down: {survivors}"


def _alive(pid: int) -> bool:
    """Running, not a zombie (pid 1 of a container may never reap the killed processes)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


def _http_status(url: str, token: str | None) -> int:
    request = urllib.request.Request(url)
    if token is not None:
        request.add_header("Authorization", f"Bearer {token}")
    try:
        with urllib.request.urlopen(request, timeout=10) as response:
            return response.status
    except urllib.error.HTTPError as err:
        return err.code


# Runs inside the job: connects through RAY_ADDRESS like the campaign CLI, and like it inside a job passes no
# runtime env of its own (the job's carries the variables; Ray refuses to merge two that set the same key).
JOB_CODE = """
import os, shutil, ray
from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy
keys = ("MS_SKIP_ASSET_DOWNLOAD_PROMPT", "HF_HUB_OFFLINE", "WANDB_MODE")
ray.init(address=os.environ.get("RAY_ADDRESS"))

@ray.remote(num_cpus=1)
def probe():
    return ray.get_runtime_context().get_node_id(), os.environ.get("WANDB_MODE"), shutil.which("tdagger")

nodes = [n["NodeID"] for n in ray.nodes() if n["Alive"]]
results = ray.get([probe.options(scheduling_strategy=NodeAffinitySchedulingStrategy(n, soft=False)).remote()
                   for n in nodes])
assert sorted(r[0] for r in results) == sorted(nodes)
print("DEPLOY_CHECK nodes", len(nodes), "cpus", int(ray.cluster_resources()["CPU"]))
print("DEPLOY_CHECK env", ",".join(f"{k}={os.environ[k]}" for k in keys), "worker", results[-1][1])
print("DEPLOY_CHECK tdagger", results[-1][2])
print("DEPLOY_CHECK upload", os.path.isfile("tdagger_dist/cli.py"), os.path.exists(".venv"), os.path.exists(".git"))
print("DEPLOY_CHECK cwd", os.getcwd(), sorted(os.listdir(".")))
"""


@pytest.mark.timeout(1200)
def test_local_cluster_runs_a_submitted_job(local_cluster: LocalCluster):
    env, dashboard = local_cluster.env, local_cluster.dashboard
    ray_cli = str(VENV / "bin" / "ray")

    # Token authentication is on: the job API refuses a missing or wrong token and takes the right one.
    mode = json.loads(urllib.request.urlopen(f"{dashboard}/api/authentication_mode", timeout=10).read())
    assert mode == {"authentication_mode": "token"}
    assert _http_status(f"{dashboard}/api/jobs/", None) == 401
    assert _http_status(f"{dashboard}/api/jobs/", secrets.token_hex(32)) == 403
    assert _http_status(f"{dashboard}/api/jobs/", local_cluster.token()) == 200

    # The dashboard listens on 127.0.0.1 only.
    import psutil

    listeners = {
        c.laddr.ip
        for c in psutil.net_connections(kind="tcp")
        if c.status == psutil.CONN_LISTEN and c.laddr.port == int(env["DASHBOARD_PORT"])
    }
    assert listeners == {"127.0.0.1"}

    # `up` is idempotent and `status` sees the cluster.
    again = _run(["up"], env)
    assert again.returncode == 0 and "already running" in again.stdout, again.stdout + again.stderr
    status = _run(["status"], env)
    assert status.returncode == 0, status.stdout + status.stderr
    assert "Active:" in status.stdout

    # Submit through the script, which follows the logs and exits 0 only if the job SUCCEEDED.
    job_id = f"tdagger-deploy-test-{uuid.uuid4().hex[:8]}"
    start = time.monotonic()
    submit = subprocess.run(
        [str(DEPLOY / "submit.sh"), "--submission-id", job_id, "--", "python", "-c", JOB_CODE],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    job_seconds = time.monotonic() - start
    assert submit.returncode == 0, submit.stdout + submit.stderr
    out = submit.stdout
    assert "DEPLOY_CHECK nodes 2 cpus 2" in out, out
    assert (
        "DEPLOY_CHECK env MS_SKIP_ASSET_DOWNLOAD_PROMPT=1,HF_HUB_OFFLINE=1,WANDB_MODE=disabled worker disabled" in out
    )
    assert f"DEPLOY_CHECK tdagger {VENV / 'bin' / 'tdagger'}" in out, out
    assert "DEPLOY_CHECK upload True False False" in out, out

    # The Jobs CLI (token from RAY_AUTH_TOKEN_PATH in env) agrees.
    status = subprocess.run(
        [ray_cli, "job", "status", "--address", dashboard, job_id], env=env, capture_output=True, text=True
    )
    assert status.returncode == 0 and f"Job '{job_id}' succeeded" in status.stdout, status.stdout + status.stderr
    logs = subprocess.run(
        [ray_cli, "job", "logs", "--address", dashboard, job_id], env=env, capture_output=True, text=True
    )
    assert "DEPLOY_CHECK nodes 2" in logs.stdout, logs.stdout + logs.stderr
    # And so does the HTTP API, given the token as a bearer header.
    request = urllib.request.Request(f"{dashboard}/api/jobs/{job_id}")
    request.add_header("Authorization", f"Bearer {local_cluster.token()}")
    info = json.loads(urllib.request.urlopen(request, timeout=10).read())
    assert info["status"] == "SUCCEEDED", info
    assert info["runtime_env"]["env_vars"]["WANDB_MODE"] == "disabled", info["runtime_env"]
    print(f"\nlocal cluster up in {local_cluster.up_seconds:.1f} s, job submitted and SUCCEEDED in {job_seconds:.1f} s")

    # The real entrypoint: a one-round tiny campaign submitted with the script's default `tdagger campaign`.
    run_dir = local_cluster.temp_dir.parent / "runs" / "tiny"
    start = time.monotonic()
    campaign = subprocess.run(
        [str(DEPLOY / "submit.sh"), "--config", "configs/tiny.yaml", "--run-dir", str(run_dir)]
        + [a for o in ("rounds=1", "demos.episodes=20", "evaluation.episodes=2") for a in ("--set", o)],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert campaign.returncode == 0, campaign.stdout[-4000:] + campaign.stderr[-4000:]
    assert "round 0:" in campaign.stdout and "report:" in campaign.stdout, campaign.stdout[-4000:]
    phases = [json.loads(line) for line in (run_dir / "phases.jsonl").read_text().splitlines()]
    assert [(p["phase"], p["round"]) for p in phases][-4:] == [
        ("gate", 0),
        ("collect", 0),
        ("finetune", 0),
        ("evaluate", 0),
    ]
    assert phases[-3]["ledger"]["retained"] == 60 and (run_dir / "report.md").is_file()
    print(f"tiny campaign as a Ray job: SUCCEEDED in {time.monotonic() - start:.1f} s")
