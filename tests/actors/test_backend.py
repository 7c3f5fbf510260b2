"""The local backend's one way to spawn an actor, and the references it resolves (no Ray)."""

import pytest

from tdagger_dist.actors.backend import ActorOptions, LocalBackend, options_of
from tdagger_dist.actors.store_writer import StoreWriter
from tdagger_dist.actors.threshold_server import ThresholdServer


class Box:
    """An actor stand-in without ``actor_options``: it echoes what it was given."""

    def __init__(self, a, *, b=0):
        self.a, self.b = a, b

    def echo(self, value, extra=None):
        return value, extra


def test_spawn_builds_the_class_in_process_and_refuses_an_injected_kill(tmp_path):
    backend = LocalBackend()
    box = backend.spawn(Box, 1, label="box", b=2)
    assert (box.target.a, box.target.b, box.label) == (1, 2, "box") and options_of(Box) == ActorOptions()
    server = backend.spawn(ThresholdServer, tmp_path / "run", label="threshold_server", beta=0.1)
    assert isinstance(server.target, ThresholdServer) and backend.threshold_client(server) is server.target
    with pytest.raises(ValueError, match=r"threshold_server: an injected kill \({'kill_after_seq': \(3,\)}\) needs"):
        backend.spawn(ThresholdServer, tmp_path / "run", label="threshold_server", kill_after_seq=(3,))
    with pytest.raises(ValueError, match=r"store_writer: an injected kill \({'kill_at'"):
        backend.spawn(StoreWriter, tmp_path / "store", label="store_writer", kill_at={"data": [0]})


def test_a_reference_is_resolved_as_an_argument_and_as_a_dict_arguments_value():
    backend = LocalBackend()
    box = backend.spawn(Box, 0, label="box")
    ref = box.submit("echo", "message")
    assert box.call("echo", ref, extra=ref) == (("message", None), ("message", None))
    assert box.call("echo", {"policy": ref, "incarnation": 2}) == (
        {"policy": ("message", None), "incarnation": 2},
        None,
    )
