import importlib.util
import os

import pytest

os.environ.setdefault("MS_SKIP_ASSET_DOWNLOAD_PROMPT", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ["WANDB_MODE"] = "disabled"


@pytest.fixture
def hide_lerobot(monkeypatch):
    """Make lerobot look uninstalled (``importlib.util.find_spec("lerobot")`` is None), installed or not."""
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "lerobot" else real(name, *a))


# -- the fast tier's check ---------------------------------------------------------------------------------------
# `make test` runs the tests not marked `slow` (the fast tier); `make test-all` runs every test with
# `--fast-tier-limit 30`, which fails the run when a fast-tier test (set-up, call and tear-down together, so a heavy
# fixture counts against the first test that uses it) takes longer than that many seconds.
def pytest_addoption(parser):
    parser.addoption(
        "--fast-tier-limit",
        type=float,
        default=None,
        help="fail the run when a test not marked slow takes longer than this many seconds (setup+call+teardown)",
    )


_FAST_TIME: dict[str, float] = {}


def pytest_runtest_logreport(report):
    if "slow" not in report.keywords:
        _FAST_TIME[report.nodeid] = _FAST_TIME.get(report.nodeid, 0.0) + report.duration


def pytest_sessionfinish(session, exitstatus):
    limit = session.config.getoption("--fast-tier-limit")
    if limit is None:
        return
    over = sorted(((t, n) for n, t in _FAST_TIME.items() if t > limit), reverse=True)
    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    if over and reporter is not None:
        reporter.write_sep("=", f"{len(over)} fast-tier test(s) over {limit:g} s: mark them slow or make them faster")
        for t, n in over:
            reporter.write_line(f"{t:7.1f} s  {n}")
    if over and session.exitstatus == 0:
        session.exitstatus = pytest.ExitCode.TESTS_FAILED
    if reporter is not None:
        total = sum(_FAST_TIME.values())
        reporter.write_line(f"fast tier: {len(_FAST_TIME)} tests, {total:.0f} s of test time")
