"""Security basics: nothing loads a pickle from disk; no secret reaches a config, log, report or the store.

The embedded Ray instance's dashboard binding is checked in ``integration/test_security_ray.py``; the deploy
scripts' token authentication and 127.0.0.1 dashboard in ``integration/test_deploy.py``.
"""

import ast
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = [p for d in ("tdagger_dist", "benchmarks", "deploy") for p in sorted((ROOT / d).rglob("*.py"))]
# calls that unpickle (module.function); np.load / torch.load are allowed only with the safe keyword values
UNPICKLERS = {("pickle", "load"), ("pickle", "loads"), ("cloudpickle", "load"), ("cloudpickle", "loads"),
              ("joblib", "load"), ("dill", "load"), ("dill", "loads"), ("pd", "read_pickle"),
              ("pandas", "read_pickle"), ("shelve", "open")}  # fmt: skip


def pickle_loads(source: str) -> list[str]:
    """Every call in ``source`` that may unpickle data: ``line: call``."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if not isinstance(node, ast.Call) or not isinstance(node.func, ast.Attribute):
            continue
        owner = node.func.value.id if isinstance(node.func.value, ast.Name) else ""
        name = node.func.attr
        kw = {k.arg: k.value for k in node.keywords}
        if (owner, name) in UNPICKLERS:
            found.append(f"{node.lineno}: {owner}.{name}")
        elif owner in ("np", "numpy") and name == "load":
            value = kw.get("allow_pickle")
            if value is not None and not (isinstance(value, ast.Constant) and value.value is False):
                found.append(f"{node.lineno}: np.load(allow_pickle=...)")
        elif owner == "torch" and name == "load":
            value = kw.get("weights_only")
            if not (isinstance(value, ast.Constant) and value.value is True):
                found.append(f"{node.lineno}: torch.load without weights_only=True")
    return found


def test_the_scanner_finds_each_kind_of_unpickling_call():
    bad = "pickle.load(f)\nnp.load(p, allow_pickle=True)\ntorch.load(p)\npd.read_pickle(p)\n"
    good = "np.load(p)\nnp.load(p, allow_pickle=False)\ntorch.load(p, weights_only=True)\njson.load(f)\n"
    assert [x.split(": ")[0] for x in pickle_loads(bad)] == ["1", "2", "3", "4"]
    assert pickle_loads(good) == []


def test_no_module_loads_a_pickle_from_disk():
    assert len(SOURCES) > 50  # the scan sees the package, the benchmarks and deploy/
    found = {str(p.relative_to(ROOT)): hits for p in SOURCES if (hits := pickle_loads(p.read_text()))}
    assert found == {}


CANARY = "tdagger-canary-0f3c9a7e51d24b6b"


def test_secrets_in_the_environment_never_reach_the_run_dir(tmp_path, monkeypatch):
    """A W&B key and a Ray token in the environment: an offline W&B run, metrics, the saved config hold neither."""
    pytest.importorskip("wandb")
    from tdagger_dist.actors.logger import CampaignLogger
    from tdagger_dist.campaign.config import CampaignConfig, config_to_yaml, save_config

    monkeypatch.setenv("WANDB_API_KEY", CANARY + "-wandb")
    monkeypatch.setenv("RAY_AUTH_TOKEN", CANARY + "-ray")
    config = CampaignConfig()
    save_config(config, tmp_path)
    log = CampaignLogger(
        tmp_path, name="t", config={**config.model_dump(mode="json"), "config_yaml": config_to_yaml(config)},
        mode="offline",
    )  # fmt: skip
    log.log({"event": "phase", "gamma": 1.0})
    log.finish()
    files = [p for p in tmp_path.rglob("*") if p.is_file()]
    assert (tmp_path / "wandb").is_dir() and len(files) > 3, files
    leaked = [str(p.relative_to(tmp_path)) for p in files if CANARY.encode() in p.read_bytes()]
    assert leaked == []
    assert json.loads((tmp_path / "metrics.jsonl").read_text().splitlines()[0])["gamma"] == 1.0
