"""The learner's torch threads default to the cores its process may run on, not to every core of the node."""

import os

import pytest

from tdagger_dist.actors.learner import Learner


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity"), reason="CPU affinity is Linux's")
def test_a_pinned_learner_trains_on_the_cores_it_is_pinned_to(tmp_path, monkeypatch):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {1})  # as under `taskset -c 1`
    assert Learner(tmp_path / "run", "PickCube-Goal").threads == 1
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2})
    assert Learner(tmp_path / "run", "PickCube-Goal").threads == 3
    assert Learner(tmp_path / "run", "PickCube-Goal", threads=2).threads == 2  # an explicit count wins
