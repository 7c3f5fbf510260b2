"""The fast tier's end-to-end checks: a local-backend campaign SIGKILLed mid-collection and resumed, on the session's
shared base policy (``conftest.tiny_base``). The Ray smoke run is ``test_ray_collection``'s two-collector test.
"""

import signal
import subprocess

from cli_helpers import ROOT, TINY, campaign_cmd, clean_env

from tdagger_dist.campaign.config import load_config
from tdagger_dist.campaign.verify import verify_run_dir
from tdagger_dist.storage import EpisodeStore
from tdagger_dist.storage.run_dir import RunDir

BASE_OVERRIDES = ["demos.episodes=20", "evaluation.episodes=2"]  # conftest.tiny_base's
MICRO = [*BASE_OVERRIDES, "resources.backend=local", "resources.collectors=1", "rounds=1", "collection.budget=40"]


def test_a_local_campaign_killed_mid_collection_resumes_to_an_exact_budget(tmp_path, adopt_tiny_base):
    run_dir = tmp_path / "run"
    adopt_tiny_base(run_dir)
    cmd = campaign_cmd(run_dir, [*MICRO, "faults.driver_kill_at=[collect/0/2]"])
    env = clean_env(tmp_path)
    killed = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    phases = [(e["phase"], e["round"]) for e in RunDir(run_dir).phases]
    assert ("gate", 0) in phases and ("collect", 0) not in phases  # killed in round 0's collection
    done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "(resumed)" in done.stdout and "report:" in done.stdout
    run = RunDir(run_dir)
    assert [(e["phase"], e["round"]) for e in run.phases][-3:] == [("collect", 0), ("finetune", 0), ("evaluate", 0)]
    budget = load_config(TINY, MICRO).collection.budget
    with EpisodeStore.open(run.store) as store:
        ledger = store.ledger(0)
        corrections = store.episode_indices(source=["correction"], round=0)
        kept = sum(store.episode(int(i)).n_expert_actions for i in corrections)
        keys = [x["key"] for x in store.records() if x["status"] != "duplicate"]
    assert ledger.retained == kept == budget == run.done("collect", 0)["ledger"]["retained"] and ledger.is_full
    assert len(keys) == len(set(keys))  # every episode id once across the kill
    assert verify_run_dir(run_dir).ok
