"""An embedded Ray instance: its dashboard listens on 127.0.0.1 only, and a secret forwarded to the workers
(``WANDB_API_KEY`` in the runtime env) reaches them but none of Ray's session files.

In a fresh interpreter (an embedded instance is started only when Ray is not connected yet).
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("ray")

pytestmark = pytest.mark.slow  # minutes: `make test-all` (the fast tier has tests/integration/test_smoke.py)

CANARY = "tdagger-canary-7d0e2b4c9a615f38"
SCRIPT = """
import json, os, sys
import psutil, ray
from tdagger_dist.actors.ray_backend import RayBackend

backend = RayBackend(runtime_env={"env_vars": {"WANDB_API_KEY": sys.argv[1]}})
port = int(backend.dashboard_url.rsplit(":", 1)[1])
listeners = sorted({c.laddr.ip for c in psutil.net_connections(kind="tcp")
                    if c.status == psutil.CONN_LISTEN and c.laddr.port == port})

@ray.remote(num_cpus=0)
def key():
    return os.environ.get("WANDB_API_KEY")

seen = ray.get(key.remote())
session = ray._private.worker._global_node.get_session_dir_path()
backend.shutdown()
print(json.dumps({"url": backend.dashboard_url, "listeners": listeners, "worker_has_key": seen == sys.argv[1],
                  "session": session}))
"""


@pytest.mark.timeout(300)
def test_embedded_dashboard_is_local_only_and_a_forwarded_key_is_in_no_session_file():
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    done = subprocess.run([sys.executable, "-c", SCRIPT, CANARY], env=env, capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr[-3000:]
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert out["url"].startswith("127.0.0.1:") and out["listeners"] == ["127.0.0.1"], out
    assert out["worker_has_key"]  # the runtime env did forward it
    files = [p for p in Path(out["session"]).rglob("*") if p.is_file() and not p.is_symlink()]
    assert len(files) > 10
    leaked = []
    for p in files:
        try:
            if CANARY.encode() in p.read_bytes():
                leaked.append(str(p))
        except OSError:  # a socket or a file that went away
            continue
    assert leaked == []
