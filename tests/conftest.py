import importlib.util
import os

import pytest

os.environ.setdefault("MS_SKIP_ASSET_DOWNLOAD_PROMPT", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ["WANDB_MODE"] = "disabled"
# Two pytest-xdist workers share two cores: OpenMP threads that spin while they wait (torch's default) slowed a
# campaign test five-fold beside another one; passive threads sleep. Set before torch loads, inherited by Ray workers.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def pytest_collection_modifyitems(config, items):
    """The slow tests first (stable: a module's tests stay in order), so xdist's workers start the long ones early
    and fill the end with short ones, instead of one worker finishing a long test alone."""
    items.sort(key=lambda item: "slow" not in item.keywords)


@pytest.fixture
def hide_lerobot(monkeypatch):
    """Make lerobot look uninstalled (``importlib.util.find_spec("lerobot")`` is None), installed or not."""
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "lerobot" else real(name, *a))


# -- the fast tier's check ---------------------------------------------------------------------------------------
# `make test` runs the tests not marked `slow` (the fast tier); `make test-all` runs every test with
# `--fast-tier-limit 60`, which fails the run when a fast-tier test's call takes longer than that many seconds, or its
# set-up longer than three times that (a session fixture shared by the tier, e.g. `tiny_base`, is paid once, by the
# first test that uses it). Slow tests carry `@pytest.mark.slow` (or a module's `pytestmark`).
def pytest_addoption(parser):
    parser.addoption(
        "--fast-tier-limit",
        type=float,
        default=None,
        help="fail the run when a test not marked slow takes longer than this many seconds (its set-up: 3 times)",
    )


_FAST: dict[tuple[str, str], float] = {}


def pytest_runtest_logreport(report):
    if "slow" not in report.keywords:
        _FAST[(report.nodeid, report.when)] = report.duration


def pytest_sessionfinish(session, exitstatus):
    if hasattr(session.config, "workerinput"):  # a pytest-xdist worker: the controller sees every report
        return
    limit = session.config.getoption("--fast-tier-limit")
    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    if limit is None or reporter is None:
        return
    allowed = {"setup": 3 * limit, "call": limit, "teardown": limit}
    over = sorted(((t, n, when) for (n, when), t in _FAST.items() if t > allowed[when]), reverse=True)
    if over:
        reporter.write_sep("=", f"{len(over)} fast-tier test phase(s) over the limit: mark them slow or speed them up")
        for t, n, when in over:
            reporter.write_line(f"{t:7.1f} s  {when:8s} {n}  (limit {allowed[when]:g} s)")
        if session.exitstatus == 0:
            session.exitstatus = pytest.ExitCode.TESTS_FAILED
    tests = {n for n, _ in _FAST}
    reporter.write_line(f"fast tier: {len(tests)} tests, {sum(_FAST.values()):.0f} s of test time (limit {limit:g} s)")
