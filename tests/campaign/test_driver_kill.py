"""The injected driver kill: seeded draws per named point, a SIGKILL once per point, then a rerun gets past it."""

import signal
import subprocess
import sys

from tdagger_dist.campaign.driver_kill import DriverKill

KILL_AT = """
import sys
from tdagger_dist.campaign.driver_kill import DriverKill
DriverKill(sys.argv[1], at=["collect/0/3"]).point("collect/0/3")
print("survived")
"""


def test_draws_are_a_function_of_seed_and_name_only():
    names = [f"collect/0/{k}" for k in range(200)]
    a, b, c = (DriverKill("/nonexistent", p=0.1, seed=s) for s in (0, 0, 1))
    drawn = [n for n in names if a.drawn(n)]
    assert drawn == [n for n in names if b.drawn(n)]  # reproducible
    assert drawn != [n for n in names if c.drawn(n)]  # another seed, other points
    assert 5 <= len(drawn) <= 40  # about p of them
    assert not DriverKill("/nonexistent").enabled and not any(DriverKill("/nonexistent").drawn(n) for n in names)


def test_a_listed_point_kills_the_process_once_and_a_rerun_passes_it(tmp_path):
    cmd = [sys.executable, "-c", KILL_AT, str(tmp_path)]
    runs = [subprocess.run(cmd, capture_output=True, text=True) for _ in "ab"]
    assert runs[0].returncode == -signal.SIGKILL and "survived" not in runs[0].stdout
    assert (tmp_path / "fault_driver_collect_0_3.done").is_file()  # written before the kill
    assert runs[1].returncode == 0 and "survived" in runs[1].stdout
