"""The campaign's Ray application metrics reach the node's Prometheus endpoint (what the dashboard charts read)."""

import socket
import time
import urllib.request
from pathlib import Path

import pytest

ray = pytest.importorskip("ray")

from tdagger_dist.actors.logger import CampaignLogger  # noqa: E402
from tdagger_dist.actors.ray_backend import RayBackend  # noqa: E402

pytestmark = pytest.mark.slow  # minutes: `make test-all` (the fast tier has tests/integration/test_smoke.py)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _scrape(port: int) -> str:
    request = urllib.request.Request(f"http://127.0.0.1:{port}/metrics")
    token = Path.home() / ".ray" / "auth_token"  # Ray 2.61 serves metrics behind its token auth
    if token.is_file():
        request.add_header("Authorization", f"Bearer {token.read_text().strip()}")
    return urllib.request.urlopen(request, timeout=5).read().decode()


@pytest.mark.timeout(300)
def test_logger_metrics_are_exported_with_their_tags(tmp_path):
    """Gamma, the budget by kind and the intervention count appear with the values last recorded."""
    port = _free_port()
    ray.init(num_cpus=1, include_dashboard=False, _metrics_export_port=port, log_to_driver=False)
    try:
        log = RayBackend().spawn(CampaignLogger, str(tmp_path), label="logger", name="m", config={}, mode="disabled")
        for i in range(4):
            ledger = {"retained": 10 * i, "spent": 11 * i, "wasted": i}
            log.call("episode", "PickCube-Goal", 0, 3.0 - 0.5 * i, i % 2 == 0, ledger)
        deadline, lines = time.monotonic() + 120, []
        while time.monotonic() < deadline:
            lines = [x for x in _scrape(port).splitlines() if x.startswith("ray_tdagger_")]
            if len(lines) >= 6:
                break
            time.sleep(2)
    finally:
        ray.shutdown()

    def value(name: str, *tags: str) -> float:
        hits = [x for x in lines if x.startswith(name + "{") and all(t in x for t in tags)]
        assert len(hits) == 1, (name, tags, lines)
        return float(hits[0].rsplit(" ", 1)[1])

    assert value("ray_tdagger_gamma", 'task="PickCube-Goal"') == pytest.approx(1.5)
    assert value("ray_tdagger_budget_actions", 'kind="retained"', 'round="0"') == 30
    assert value("ray_tdagger_budget_actions", 'kind="wasted"', 'round="0"') == 3
    assert value("ray_tdagger_episodes_total", 'task="PickCube-Goal"') == 4
    assert value("ray_tdagger_interventions_total", 'task="PickCube-Goal"') == 2
