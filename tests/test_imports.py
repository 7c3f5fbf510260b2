"""The pure packages must not pull in ray (and core not torch or mani_skill): checked in a fresh interpreter.

The static contract is ``lint-imports`` (pyproject.toml); this checks what really gets imported at run time,
including the campaign driver and the local backend, which must work without Ray.
"""

import subprocess
import sys

import pytest

CHECK = """
import sys, importlib
for m in {modules!r}:
    importlib.import_module(m)
bad = sorted(f for f in {forbidden!r} if f in sys.modules)
print(",".join(bad))
"""


@pytest.mark.parametrize(
    ("modules", "forbidden"),
    [
        (["tdagger_dist.core"], ["ray", "torch", "mani_skill", "zarr"]),
        (
            [
                "tdagger_dist.sim",
                "tdagger_dist.sim.envs",
                "tdagger_dist.sim.oracle",
                "tdagger_dist.sim.factory",
            ],
            ["ray"],
        ),
        (["tdagger_dist.storage", "tdagger_dist.storage.sampler", "tdagger_dist.storage.export"], ["ray", "torch"]),
        (
            [
                "tdagger_dist.learner",
                "tdagger_dist.rollouts",
                "tdagger_dist.rollouts.gate",
                "tdagger_dist.evaluation",
                "tdagger_dist.evaluation.report",
            ],
            ["ray"],
        ),
        (
            [
                "tdagger_dist.campaign.driver",
                "tdagger_dist.campaign.scheduler",
                "tdagger_dist.actors.backend",
                "tdagger_dist.actors.collector",
                "tdagger_dist.actors.threshold_server",
                "tdagger_dist.actors.learner",
                "tdagger_dist.actors.logger",
                "tdagger_dist.campaign.config",
            ],
            ["ray"],
        ),
    ],
)
def test_pure_packages_do_not_import_forbidden(modules, forbidden):
    out = subprocess.run(
        [sys.executable, "-c", CHECK.format(modules=modules, forbidden=forbidden)],
        capture_output=True,
        text=True,
        check=True,
        timeout=300,
    )
    assert out.stdout.strip().splitlines()[-1:] in ([], [""]), f"{modules} imported {out.stdout.strip()}"


def test_the_check_itself_detects_an_import():
    out = subprocess.run(
        [sys.executable, "-c", CHECK.format(modules=["json"], forbidden=["json"])],
        capture_output=True,
        text=True,
        check=True,
    )
    assert out.stdout.strip() == "json"
