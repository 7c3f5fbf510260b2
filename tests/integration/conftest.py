"""A tiny-campaign base policy trained once per test session and adopted by the campaigns that only need one.

``configs/tiny.yaml`` with 20 demos: D_ID, pi_0 (300 BC steps) and its evaluation on PickCube-Goal, prepared on the
local backend. A campaign whose test is about what happens after the base (budgets, resume, the bench's grid)
adopts these phases (``campaign.bench.adopt``) instead of training its own; the tests that compare whole runs across
backends (``test_ray_with_one_collector_reproduces_the_local_backend``) still train theirs.
"""

import shutil
from pathlib import Path

import pytest
from filelock import FileLock

from tdagger_dist.campaign.bench import adopt
from tdagger_dist.campaign.config import load_config
from tdagger_dist.campaign.driver import Campaign
from tdagger_dist.storage.run_dir import Phase, RunDir

TINY = Path(__file__).resolve().parents[2] / "configs" / "tiny.yaml"
BASE_OVERRIDES = ["demos.episodes=20", "evaluation.episodes=2"]


@pytest.fixture(scope="session")
def tiny_base(tmp_path_factory, worker_id) -> RunDir:
    """The prepared run dir (phases demos, base, evaluate of the base).

    Under pytest-xdist the workers share one: the first to need it prepares it under the session's common temp dir
    while the others wait on a file lock (and then read it; adopters only copy from it).
    """
    if worker_id == "master":
        root = tmp_path_factory.mktemp("tiny_base")
    else:
        root = tmp_path_factory.getbasetemp().parent / "tiny_base"
        root.mkdir(exist_ok=True)
    run_dir = root / "run"
    with FileLock(str(root / "prepare.lock")):
        if RunDir(run_dir).done(Phase.EVALUATE, None) is None:
            shutil.rmtree(run_dir, ignore_errors=True)  # a worker that died half way leaves a partial one
            Campaign(load_config(TINY, [*BASE_OVERRIDES, "resources.backend=local"]), run_dir).prepare(gate=False)
    return RunDir(run_dir)


@pytest.fixture
def adopt_tiny_base(tiny_base):
    """``adopt_tiny_base(run_dir, with_evaluation=True)``: seed a run dir with the shared D_ID and pi_0."""

    def seed(run_dir: Path, *, with_evaluation: bool = True) -> None:
        phases = [(Phase.DEMOS, None), (Phase.BASE, None)]
        adopt(tiny_base, RunDir(run_dir), [*phases, (Phase.EVALUATE, None)] if with_evaluation else phases)

    return seed
