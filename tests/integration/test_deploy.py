"""deploy/: the YAML files parse and carry the right fields (fast); a real local cluster runs a submitted job.

The cluster test starts `deploy/local_cluster.sh up` (a head and one worker raylet, token auth on) in its own
temp dir, on free ports, with its own token file, so it never touches another Ray instance of the machine (an
embedded `ray.init()` of a concurrent test run), and it always stops exactly that cluster again.
"""

from __future__ import annotations

import contextlib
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

pytestmark = pytest.mark.slow  # minutes: `make test-all` (the fast tier has tests/integration/test_smoke.py)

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
        (["local_cluster.sh", "kill-node"], "kill-node takes one node id"),
        (["local_cluster.sh", "kill-node", "not-hex"], "'not-hex' is not a node id"),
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


@contextlib.contextmanager
def _cluster(settings: dict[str, str]) -> Iterator[LocalCluster]:
    """`local_cluster.sh up` with ``settings``, in a temp dir of its own; `down` and checked gone at the end."""
    # A short path: Ray's unix sockets live under it (108-byte limit).
    root = Path(tempfile.mkdtemp(prefix="tdr-", dir="/tmp"))
    temp_dir = root / "ray"
    env = _isolated_env(temp_dir, {"OBJECT_STORE_MB": "256", "WANDB_MODE": "disabled", **settings})
    pids: set[int] = set()
    try:
        start = time.monotonic()
        proc = _run(["up"], env)
        up_seconds = time.monotonic() - start
        assert proc.returncode == 0, proc.stdout + proc.stderr
        assert f"up: {int(settings['NUM_WORKERS']) + 1} node(s)" in proc.stdout, proc.stdout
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


@pytest.fixture
def local_cluster() -> Iterator[LocalCluster]:
    """A head and one worker raylet, one CPU each."""
    with _cluster({"NUM_CPUS": "1", "NUM_WORKERS": "1", "WORKER_CPUS": "1"}) as cluster:
        yield cluster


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


@pytest.mark.timeout(1500)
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
        timeout=900,  # 2-3 min alone on one core; over 600 s with a second test worker and a bench on the same core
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


# ------------------------------------------------------------------------- slow: a campaign over three nodes


def _wait_for(what: str, check, proc: subprocess.Popen, log: Path, timeout: float = 600.0):
    """Poll ``check()`` until it returns something truthy; fail if the campaign exits or time runs out first."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = check()
        if value:
            return value
        if proc.poll() is not None:
            pytest.fail(f"the campaign exited ({proc.returncode}) before {what}:\n{log.read_text()[-4000:]}")
        time.sleep(0.5)
    pytest.fail(f"no {what} within {timeout:.0f} s:\n{log.read_text()[-4000:]}")


def _jsonl(path: Path) -> list[dict]:
    if not path.exists():
        return []
    lines = path.read_text().splitlines()
    out = []
    for line in lines:
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:  # a line being written
            break
    return out


@pytest.mark.timeout(1500)
def test_a_campaign_over_three_nodes_survives_losing_a_worker_node_mid_round(tmp_path, adopt_tiny_base):
    """A head with no CPU (the run dir's machine) and two worker raylets; the central actors pinned to the head, the
    collectors spread over the workers; the node of collector 0 is SIGKILLed during round 0's collection.

    Its collector comes back on the other worker (Ray restarts it; the driver reinstalls the policy from the object
    store and the gate); the campaign finishes with the budget exact, every episode id once, and `verify` clean.
    """
    from tdagger_dist.campaign.config import load_config
    from tdagger_dist.campaign.verify import verify_run_dir
    from tdagger_dist.core.budget import DecisionStatus
    from tdagger_dist.storage import EpisodeStore

    budget = 600
    overrides = ["rounds=1", "demos.episodes=20", "evaluation.episodes=2", f"collection.budget={budget}",
                 "resources.restart_timeout_s=180"]  # fmt: skip
    with _cluster({"NUM_CPUS": "0", "NUM_WORKERS": "2", "WORKER_CPUS": "2"}) as cluster:
        where = cluster_procs.nodes(cluster.temp_dir)
        names = {node: Path(d).name if d != str(cluster.temp_dir) else "head" for node, d in where.items()}
        assert sorted(names.values()) == ["head", "worker-1", "worker-2"], where
        head = next(n for n, name in names.items() if name == "head")

        run_dir = tmp_path / "multinode"  # outlives the cluster's temp dir
        adopt_tiny_base(run_dir)  # D_ID and pi_0 from the session's shared base: this test is about round 0
        gcs = cluster_procs.gcs_address(cluster.temp_dir)
        log = run_dir.parent / "campaign.log"
        command = [str(VENV / "bin" / "tdagger"), "campaign", "--config", str(REPO / "configs" / "tiny.yaml"),
                   "--run-dir", str(run_dir), "--address", gcs]  # fmt: skip
        for o in overrides:
            command += ["--set", o]
        with log.open("w") as out:
            proc = subprocess.Popen(command, env=cluster.env, stdout=out, stderr=subprocess.STDOUT, cwd=REPO)
        try:
            start = _wait_for("a placement record", lambda: _jsonl(run_dir / "placement.jsonl"), proc, log)
            placed = {e["actor"]: e["node"] for e in start}
            for actor in ("threshold_server", "store_writer", "learner", "logger"):
                assert placed[actor] == head, (actor, names.get(placed[actor]))  # the run dir's machine
            collectors = [placed["collector 0"], placed["collector 1"]]
            assert sorted(names[n] for n in collectors) == ["worker-1", "worker-2"]  # spread, one per worker

            def feedback_of_round_0():
                return [e for e in _jsonl(run_dir / "threshold_log.jsonl")
                        if e["kind"] == "feedback" and e["round"] == 0]  # fmt: skip

            _wait_for("an intervention of round 0", feedback_of_round_0, proc, log)
            assert not any(e["phase"] == "collect" for e in _jsonl(run_dir / "phases.jsonl"))  # still collecting
            killed = _run(["kill-node", collectors[0]], cluster.env)
            assert killed.returncode == 0, killed.stdout + killed.stderr
            assert collectors[0] not in cluster_procs.nodes(cluster.temp_dir)
            rc = proc.wait(timeout=1200)
        finally:
            if proc.poll() is None:
                proc.kill()
        text = log.read_text()
        assert rc == 0, text[-4000:]

    restarts = [e for e in _jsonl(run_dir / "placement.jsonl") if e["event"] == "restart"]
    assert [e["actor"] for e in restarts] == ["collector 0"], (restarts, text[-4000:])
    assert restarts[0]["node"] == collectors[1]  # back on the worker left
    assert "collector 0 died" in text, text[-4000:]

    config = load_config(REPO / "configs" / "tiny.yaml", overrides)
    phases = [(e["phase"], e["round"]) for e in _jsonl(run_dir / "phases.jsonl")]
    assert phases[-4:] == [("gate", 0), ("collect", 0), ("finetune", 0), ("evaluate", 0)], phases
    collect = next(e for e in _jsonl(run_dir / "phases.jsonl") if e["phase"] == "collect")
    assert collect["ledger"]["retained"] == budget == config.collection.budget
    with EpisodeStore.open(run_dir / "store") as store:
        ledger = store.ledger(0)
        assert ledger.retained == budget and ledger.is_full
        records = [x for x in store.records() if x["status"] != DecisionStatus.DUPLICATE.value]
        keys = [x["key"] for x in records]
        assert len(keys) == len(set(keys))  # every episode id once
        corrections = store.episode_indices(source=["correction"], round=0)
        episodes = [store.episode(int(i)) for i in corrections]
        assert sum(ep.n_expert_actions for ep in episodes) == budget
        assert {ep.policy_version for ep in episodes} == {0}
    incarnations = [e["incarnation"] for e in _jsonl(run_dir / "incarnations.jsonl") if e["actor_id"] == 0]
    assert incarnations[-1] == incarnations[-2] + 1  # the restart on worker 2 is a new incarnation
    after = sum(f"/a0/i{incarnations[-1]}/" in k for k in keys)  # what it committed (0 if the round filled first)
    result = verify_run_dir(run_dir)
    assert result.ok, result.violations
    print(
        f"\nthree nodes, worker {names[collectors[0]]} killed mid-round: {collect['episodes']} episodes, "
        f"lost {collect.get('lost')}, retained {budget}/{budget}; collector 0 back on {names[collectors[1]]}, "
        f"{after} episodes committed there"
    )
