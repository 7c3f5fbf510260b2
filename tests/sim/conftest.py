import pytest

from tdagger_dist.sim.factory import make_env

_ENVS: dict = {}


@pytest.fixture(scope="session")
def env_cache():
    """One env per (task, condition) for the whole session: building a ManiSkill scene costs ~1 s."""

    def get(task: str, condition: str):
        key = (task, condition)
        if key not in _ENVS:
            _ENVS[key] = make_env(task, condition)
        return _ENVS[key]

    yield get
    for env in _ENVS.values():
        env.close()
    _ENVS.clear()
