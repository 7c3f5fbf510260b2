"""A person in a real browser drives a campaign's robot: the page, the keys, the store, FTA and the budget.

A tiny local-backend campaign with ``experts.kind=mixed`` (one pool oracle and up to one person, preferred while
their page is open; two collectors) runs in a subprocess and serves its page; a scripted person in headless chromium
(Playwright, Debian's ``/usr/bin/chromium``) takes over when asked and holds the keys that follow the page's hint
(the scripted oracle's action). The person drives the first takeover and ends it with ``f``, and closes the page a
few steps into the second one (the scripted oracle finishes it: ``on_disconnect=oracle``); the pool's oracle serves
the rest of the round.
"""

import json
import os
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from cli_helpers import ROOT, TINY, campaign_cmd, clean_env

from tdagger_dist.campaign.config import load_config
from tdagger_dist.campaign.verify import verify_run_dir
from tdagger_dist.storage import EpisodeStore
from tdagger_dist.storage.run_dir import RunDir

pytestmark = pytest.mark.slow

CHROMIUM = Path("/usr/bin/chromium")
PEOPLE = ["demos.episodes=20", "evaluation.episodes=2", "resources.backend=local", "rounds=1",
          "collection.budget=80", "experts.kind=mixed", "experts.count=1", "experts.hint=true",
          "experts.on_disconnect=oracle", "experts.view_size=96"]  # fmt: skip
#: The hint's component above which the person holds that axis's key.
HINT_DEAD = 0.1
AXIS_KEYS = {0: ("ArrowUp", "ArrowDown"), 1: ("ArrowLeft", "ArrowRight"), 2: ("ShiftRight", "ShiftLeft")}


class Person:
    """A scripted person on one page: takes over when asked, holds the keys the hint says."""

    def __init__(self, browser, url: str) -> None:
        self.page = browser.new_page(viewport={"width": 900, "height": 640})
        self.page.goto(url)
        self.held: set[str] = set()
        self.frames: set[str] = set()

    def state(self) -> str:
        return (self.page.text_content("#state") or "").strip().lower()

    def follow(self) -> None:
        """One look at the page: engage when asked; when driving, hold the hint's keys and match its gripper."""
        state = self.state()
        if state == "asked":
            self.page.keyboard.press("Space")
            return
        if state != "driving":
            self.release()
            return
        src = self.page.get_attribute("#frame", "src")
        if src:
            self.frames.add(src[-64:])
        raw = self.page.get_attribute("#hint", "data-hint")
        if not raw:
            return
        hint = json.loads(raw)
        want = {AXIS_KEYS[i][0 if hint[i] > 0 else 1] for i in range(3) if abs(hint[i]) > HINT_DEAD}
        for key in self.held - want:
            self.page.keyboard.up(key)
        for key in want - self.held:
            self.page.keyboard.down(key)
        self.held = want
        is_open = (self.page.text_content("#gripper") or "").strip() == "open"
        if (hint[6] < 0) == is_open:
            self.page.keyboard.press("g")

    def release(self) -> None:
        for key in self.held:
            self.page.keyboard.up(key)
        self.held = set()

    def drive(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.follow()
            time.sleep(0.05)

    def drive_until(self, done, timeout_s: float) -> None:
        """Follow the hint until ``done()`` (a loaded machine streams frames slower) or ``timeout_s``."""
        end = time.monotonic() + timeout_s
        while not done() and time.monotonic() < end:
            self.follow()
            time.sleep(0.05)

    def wait_for(self, state: str, timeout_s: float) -> None:
        end = time.monotonic() + timeout_s
        while self.state() != state:
            assert time.monotonic() < end, f"the page never showed {state!r} (it shows {self.state()!r})"
            time.sleep(0.05)

    def latency_ms(self) -> float:
        return float(self.page.get_attribute("#latency", "data-median-ms") or "nan")


@pytest.mark.skipif(not CHROMIUM.exists(), reason=f"no browser at {CHROMIUM} (scripts/setup.sh installs chromium)")
def test_a_person_in_the_browser_drives_takeovers_and_a_closed_page_loses_nothing(tmp_path, adopt_tiny_base):
    from playwright.sync_api import sync_playwright

    run_dir = tmp_path / "run"
    adopt_tiny_base(run_dir)
    cmd = campaign_cmd(run_dir, list(PEOPLE))
    env = clean_env(tmp_path)
    log = (tmp_path / "campaign.log").open("w")
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT, text=True)
    try:
        teleop = RunDir(run_dir).teleop
        deadline = time.monotonic() + 300
        while not teleop.is_file():
            assert proc.poll() is None, (tmp_path / "campaign.log").read_text()[-3000:]
            assert time.monotonic() < deadline, "the campaign never served its page"
            time.sleep(0.5)
        url = json.loads(teleop.read_text())["url"]
        assert oct(teleop.stat().st_mode & 0o777) == "0o600"  # the token is the owner's
        with sync_playwright() as pw:
            browser = pw.chromium.launch(
                executable_path=str(CHROMIUM), headless=True, args=["--no-sandbox", "--disable-gpu",
                                                                    "--disable-dev-shm-usage"]
            )  # fmt: skip
            wrong = browser.new_page()
            assert wrong.goto(url.replace("token=", "token=x")).status == 403
            ana = Person(browser, url + "&person=ana")
            ana.wait_for("asked", timeout_s=300)  # the first takeover
            ana.drive(2.5)
            ana.drive_until(lambda: len(ana.frames) >= 3, timeout_s=60)  # at least 3 frames, however slow
            shot = os.environ.get("TDAGGER_SCREENSHOT")
            ana.page.screenshot(path=shot or str(tmp_path / "teleop.png"))
            latency = ana.latency_ms()
            ana.release()
            ana.page.keyboard.press("f")  # the person ends it
            frames = len(ana.frames)
            ana.wait_for("asked", timeout_s=120)  # the second takeover
            ana.drive(1.0)
            ana.page.close()  # mid-takeover: the scripted oracle finishes it
            browser.close()
        proc.wait(timeout=600)  # the pool's oracle serves the rest
    finally:
        if proc.poll() is None:
            proc.kill()
        log.close()
    out = (tmp_path / "campaign.log").read_text()
    assert proc.returncode == 0, out[-3000:]
    assert frames >= 3, "the frames did not advance"
    assert np.isfinite(latency) and latency > 0, f"key-to-robot latency {latency} ms"
    print(f"key-to-robot latency, median: {latency:.0f} ms")  # noqa: T201 - the measurement the issue asks for

    run = RunDir(run_dir)
    budget = load_config(TINY, PEOPLE).collection.budget
    with EpisodeStore.open(run.store) as store:
        corrections = [store.episode(int(i)) for i in store.episode_indices(source=["correction"], round=0)]
        records = [r for r in store.records() if r["round"] == 0 and r["source"] == "correction"]
        ledger = store.ledger(0)
    assert ledger.retained == budget == sum(e.n_expert_actions for e in corrections) and ledger.is_full
    # the first takeover: the person's alone, ended with f (the simulator says whether it succeeded)
    assert records[0]["experts"] == [[records[0]["takeover_step"], "human", "ana"]]
    # the second: the person's, then the scripted oracle's from the step the page closed
    handed = [e for e in corrections if [g[1:] for g in e.experts] == [("human", "ana"), ("oracle", "oracle")]]
    assert len(handed) == 1, [r["experts"] for r in records[:3]]
    ep = handed[0]
    human = ep.action[ep.human_mask]
    assert len(human) >= 3 and ep.human_mask.sum() + (ep.expert & ~ep.human_mask).sum() == ep.n_expert_actions
    # every human action is a key's: translation in {-0.5, 0, 0.5}, no rotation, the gripper open or closed
    assert set(np.round(human[:, :3], 4).ravel()) <= {-0.5, 0.0, 0.5} and not human[:, 3:6].any()
    assert set(human[:, 6].tolist()) <= {-1.0, 1.0} and np.abs(human[:, :3]).sum() > 0
    assert np.abs(np.diff(ep.obs[ep.human_mask], axis=0)).max() > 0  # the keys moved the robot
    # the rest were the pool oracle's
    assert all(e.experts[0][1:] == ("oracle", "oracle-0") for e in corrections if e is not ep)
    collect = run.done("collect", 0)
    feedback = [e for e in run.read_threshold_log() if e["kind"] == "feedback"]
    assert len(feedback) == collect["takeovers"] >= 3  # FTA heard every takeover, the person's too
    assert collect["experts"]["disconnects"] == 1 and collect["experts"]["interventions"] == collect["takeovers"]
    assert collect["lost"] == 0 and collect["skipped_seeds"] == []  # no request lost with the page
    assert verify_run_dir(run_dir).ok
