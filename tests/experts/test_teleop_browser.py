"""The teleoperation page in a real browser (Debian's chromium, headless) against a real pool and a fake robot."""

import io
import json
import math
import os
import threading
import time
from pathlib import Path

import pytest
from experts_helpers import wait_for
from PIL import Image, ImageDraw

from tdagger_dist.experts import ExpertPool
from tdagger_dist.experts.teleop import TeleopServer, make_app

pytestmark = pytest.mark.xdist_group("test_teleop_browser")  # one xdist worker: module fixtures built once

CHROMIUM = "/usr/bin/chromium"
TOKEN = "browser-token"
HINT = [0.5, -0.5, 0.5, 0.0, 0.0, 0.0, 1.0]  # the scripted expert's suggestion: +x, -y, +z


def jpeg(tick: int) -> bytes:
    """A 64x64 frame whose colour and square move with ``tick``."""
    img = Image.new("RGB", (64, 64), ((tick * 23) % 256, 60, 140))
    x = (tick * 5) % 48
    ImageDraw.Draw(img).rectangle([x, 24, x + 15, 39], fill=(250, 250, 250))
    buf = io.BytesIO()
    img.save(buf, format="JPEG", quality=80)
    return buf.getvalue()


class FakeRobot(threading.Thread):
    """A robot at 10 Hz: asks for an expert, publishes frames and status, applies fresh commands to a position."""

    def __init__(self, pool: ExpertPool, robot: str = "robot-0", margin: float = 1.2) -> None:
        super().__init__(name=f"fake-{robot}", daemon=True)
        self.pool, self.robot, self.margin = pool, robot, margin
        self.lock = threading.Lock()
        self.pos = [0.0, 0.0, 0.0]
        self.step, self.applied_seq = 0, -1
        self.ticket: str | None = None
        self.done: str | None = None
        self.disconnected = False
        self.error: BaseException | None = None
        self.granted = threading.Event()
        self.halt = threading.Event()

    def run(self) -> None:
        try:
            self.ticket = self.pool.request(self.robot, self.margin, context={"episode": 3})
            while not self.pool.poll(self.ticket):
                if self.halt.wait(0.02):
                    return
            self.granted.set()
            scores = [2.0 + 0.3 * i for i in range(18)]
            tick = 0
            while not self.halt.is_set():
                t0 = time.monotonic()
                cmd = self.pool.command(self.ticket)
                if not cmd["connected"]:
                    self.disconnected = True
                    return
                with self.lock:
                    if cmd["engaged"] and cmd["action"] is not None and cmd["age_s"] <= 0.5:
                        self.pos = [p + 0.01 * a for p, a in zip(self.pos, cmd["action"][:3], strict=True)]
                        self.step += 1
                        self.applied_seq = cmd["seq"]
                    status = {
                        "step": 40 + self.step,
                        "horizon": 200,
                        "scores": scores,
                        "gamma": 5.9,
                        "budget_left": 120 - self.step,
                        "instruction": "push the cube to the goal",
                        "applied_seq": self.applied_seq,
                        "hint": HINT,
                    }
                if cmd["done"] is not None:
                    self.done = cmd["done"]
                    self.pool.release(self.ticket)
                    return
                self.pool.publish(self.ticket, jpeg(tick), status)
                tick += 1
                self.halt.wait(max(0.0, 0.1 - (time.monotonic() - t0)))
        except BaseException as exc:  # reported by the test
            self.error = exc


@pytest.fixture(scope="module")
def browser():
    if not os.path.exists(CHROMIUM):
        pytest.skip(f"no browser at {CHROMIUM} (scripts/setup.sh installs Debian's chromium with EXTRAS=dev)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = pw.chromium.launch(
            executable_path=CHROMIUM, headless=True, args=["--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage"]
        )
        yield b
        b.close()


@pytest.fixture
def served():
    pool = ExpertPool(kind="human", count=2)
    with TeleopServer(make_app(pool, TOKEN)) as server:
        yield pool, server


@pytest.fixture
def robots():
    made: list[FakeRobot] = []

    def make(pool, **kw):
        made.append(FakeRobot(pool, **kw))
        made[-1].start()
        return made[-1]

    yield make
    for r in made:
        r.halt.set()
        r.join(2.0)
    assert [r.error for r in made] == [None] * len(made)


def open_page(browser, server, person=""):
    page = browser.new_page(viewport={"width": 900, "height": 680})
    page.goto(server.url(TOKEN, person=person))
    page.wait_for_selector("#state.idle")
    return page


def state_of(page):
    return page.text_content("#state")


def test_a_person_takes_over_drives_by_the_hint_and_ends_it(browser, served, robots, tmp_path, record_property):
    pool, server = served
    page = open_page(browser, server, person="ada")
    wait_for(lambda: pool.stats()["experts"] == 1, what="the page to join")
    robot = robots(pool)
    page.wait_for_selector("#state.asked", timeout=5000)
    assert page.text_content("#robot") == "robot-0"
    page.keyboard.press("Space")
    page.wait_for_selector("#state.driving", timeout=5000)
    page.wait_for_selector("#hint[data-hint]", timeout=5000)
    assert page.text_content("#why") == "score 7.1 > γ 5.9"
    assert page.text_content("#instruction") == "push the cube to the goal"
    assert page.text_content("#budget") == "120"

    hint = json.loads(page.get_attribute("#hint", "data-hint"))
    keys = ["ArrowUp" if hint[0] > 0 else "ArrowDown", "ArrowLeft" if hint[1] > 0 else "ArrowRight",
            "ShiftRight" if hint[2] > 0 else "ShiftLeft"]  # fmt: skip
    src0 = page.get_attribute("#frame", "src")
    for k in keys:
        page.keyboard.down(k)
    page.wait_for_timeout(700)
    page.wait_for_selector("#latency[data-median-ms]", timeout=3000)
    shot = Path(os.environ.get("TDAGGER_SCREENSHOT") or tmp_path / "teleop.png")
    shot.parent.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(shot))
    for k in reversed(keys):
        page.keyboard.up(k)
    src1 = page.get_attribute("#frame", "src")

    assert src0 and src1 and src0.startswith("data:image/jpeg;base64,") and src1 != src0, "frames do not advance"
    median = float(page.get_attribute("#latency", "data-median-ms"))
    last = float(page.get_attribute("#latency", "data-last-ms"))
    record_property("key_to_robot_median_ms", median)
    (tmp_path / "latency.json").write_text(json.dumps({"median_ms": median, "last_ms": last}))
    assert math.isfinite(median) and median > 0, f"key-to-robot latency median {median} ms (last {last} ms)"
    assert median < 1000, f"key-to-robot latency median {median} ms (last {last} ms) is over a second"
    with robot.lock:
        pos, step = list(robot.pos), robot.step
    assert step > 0 and [math.copysign(1, p) for p in pos] == [math.copysign(1, h) for h in hint[:3]], (
        f"the robot moved to {pos} for the hint {hint[:3]}; latency median {median} ms"
    )
    assert page.text_content("#step").endswith("/ 200")

    page.keyboard.press("s")
    wait_for(lambda: robot.done is not None, what="the robot to hear done")
    assert robot.done == "success"
    page.wait_for_selector("#state.idle", timeout=3000)
    page.close()


def test_a_wrong_token_shows_no_robot(browser, served):
    pool, server = served
    page = browser.new_page()
    response = page.goto(server.url("not-the-token"))
    assert response is not None and response.status == 403
    assert page.locator("#frame").count() == 0 and "forbidden" in page.content()
    assert pool.stats()["experts"] == 0
    page.close()


def test_closing_the_page_mid_takeover_hands_the_robot_back_within_a_second(browser, served, robots):
    pool, server = served
    page = open_page(browser, server)
    robot = robots(pool)
    page.wait_for_selector("#state.asked", timeout=5000)
    page.keyboard.press("Space")
    page.wait_for_selector("#state.driving", timeout=5000)
    assert pool.command(robot.ticket)["connected"] is True
    t0 = time.monotonic()
    page.close()
    wait_for(lambda: not pool.command(robot.ticket)["connected"], timeout=1.0, what="connected False")
    took = time.monotonic() - t0
    assert took < 1.0, f"the disconnect took {took:.3f} s"
    wait_for(lambda: robot.disconnected, timeout=1.0, what="the robot to see the disconnect")
    assert pool.stats()["experts"] == 0


def test_two_pages_one_robot_only_one_is_asked(browser, served, robots):
    pool, server = served
    pages = [open_page(browser, server, person=p) for p in ("ada", "bob")]
    wait_for(lambda: pool.stats()["experts"] == 2, what="both pages to join")
    robots(pool)
    wait_for(lambda: "asked" in [state_of(p) for p in pages], what="a page to be asked")
    time.sleep(0.5)  # several views later
    states = sorted(state_of(p) for p in pages)
    assert states == ["asked", "idle"], states
    for p in pages:
        p.close()


FAKE_PAD = """
window.__pad = {id: "fake pad", index: 0, connected: true, mapping: "standard", axes: [0, 0, 0, 0],
                buttons: Array.from({length: 17}, () => ({pressed: false, touched: false, value: 0}))};
Object.defineProperty(navigator, "getGamepads", {value: () => [window.__pad], configurable: true});
"""


def test_a_gamepad_drives_and_its_a_button_toggles_the_gripper(browser, served, robots):
    pool, server = served
    page = browser.new_page()
    page.add_init_script(FAKE_PAD)
    page.goto(server.url(TOKEN))
    page.wait_for_selector("#state.idle")
    robot = robots(pool)
    page.wait_for_selector("#state.asked", timeout=5000)
    page.keyboard.press("Space")
    page.wait_for_selector("#state.driving", timeout=5000)
    page.evaluate("window.__pad.axes[1] = -1.0")  # left stick up: +x
    wait_for(lambda: robot.pos[0] > 0.005, timeout=3.0, what="the stick to move the robot")
    page.evaluate("window.__pad.axes[1] = 0.0")
    with robot.lock:
        assert robot.pos[1] == 0.0 and robot.pos[2] == 0.0, robot.pos
    page.evaluate("window.__pad.buttons[0] = {pressed: true, touched: true, value: 1}")
    page.wait_for_selector("#gripper:text('closed')", timeout=2000)
    wait_for(lambda: pool.command(robot.ticket)["action"][6] == -1.0, timeout=2.0, what="the gripper command")
    page.close()
