import json
import time

import httpx
import pytest
from experts_helpers import wait_for
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from tdagger_dist.experts import ExpertPool
from tdagger_dist.experts.keys import input_to_action
from tdagger_dist.experts.teleop import TeleopServer, make_app, parse_message

TOKEN = "s3cret-token"


def recv_until(ws, pred, limit=500):
    """The first message satisfying ``pred`` (views arrive at 50 Hz, so a limit bounds the wait)."""
    for _ in range(limit):
        msg = ws.receive_json()
        if pred(msg):
            return msg
    raise AssertionError(f"no matching message in {limit}")


def view_in(state):
    return lambda m: m["type"] == "view" and m["state"] == state


@pytest.fixture
def pool():
    return ExpertPool(kind="human", count=1)


@pytest.fixture
def client(pool):
    with TestClient(make_app(pool, TOKEN, rate_hz=50.0)) as c:
        yield c


def test_page_needs_the_token(client):
    ok = client.get("/", params={"token": TOKEN})
    assert ok.status_code == 200
    assert 'id="frame"' in ok.text and 'id="latency"' in ok.text
    assert ok.headers["cache-control"] == "no-store"
    assert client.get("/", params={"token": "wrong"}).status_code == 403
    assert client.get("/").status_code == 403
    assert 'id="frame"' not in client.get("/").text
    assert client.get("/", params={"token": "ünïcode"}).status_code == 403


def test_healthz_needs_no_token(client):
    r = client.get("/healthz")
    assert r.status_code == 200 and r.json() == {"ok": True}


@pytest.mark.parametrize("query", ["?token=wrong&person=eve", "?person=eve", ""])
def test_a_socket_with_a_wrong_token_is_refused_before_joining(client, pool, query):
    with pytest.raises(WebSocketDisconnect) as exc, client.websocket_connect("/ws" + query) as ws:
        ws.receive_json()
    assert exc.value.code == 1008
    assert pool.stats()["experts"] == 0


def test_a_person_drives_a_robot_end_to_end(client, pool):
    with client.websocket_connect(f"/ws?token={TOKEN}&person=ada") as ws:
        hello = ws.receive_json()
        assert hello["type"] == "hello" and hello["person"] == "ada" and hello["rate_hz"] == 50.0
        expert = hello["expert"]
        assert pool.stats()["experts"] == 1
        assert recv_until(ws, view_in("idle"))["expert"] == expert

        ticket = pool.request("robot-3", margin=float("nan"), context={"episode": 7})
        assert pool.poll(ticket) == {"expert": expert, "kind": "human", "person": "ada"}
        pool.publish(ticket, b"\xff\xd8jpeg-1", {"step": 4, "horizon": 50, "scores": [1.0, 6.5], "gamma": 5.9})
        asked = recv_until(ws, view_in("asked"))
        assert asked["robot"] == "robot-3" and asked["ticket"] == ticket
        assert asked["margin"] is None  # -inf (an unknown margin) goes out as null
        assert asked["context"] == {"episode": 7}
        assert asked["status"]["gamma"] == 5.9
        assert asked["frame"] == "/9hqcGVnLTE="  # base64 of the JPEG bytes
        # an unchanged frame is not sent again
        assert recv_until(ws, view_in("asked"))["frame"] is None
        pool.publish(ticket, b"\xff\xd8jpeg-2", {"step": 5})
        assert recv_until(ws, lambda m: m["type"] == "view" and m["frame"] is not None)["status"] == {"step": 5}

        ws.send_json({"type": "engage"})
        recv_until(ws, view_in("driving"))
        assert pool.command(ticket)["engaged"] is True

        keys = ["ArrowUp", "ShiftLeft", "KeyQ"]
        ws.send_json({"type": "input", "seq": 3, "keys": keys, "axes": [0.0, 0.0, 0.0, 0.0], "gripper": -1})
        cmd = wait_for(lambda: (c := pool.command(ticket))["seq"] == 3 and c, what="the input to reach the pool")
        assert cmd["action"] == input_to_action(keys, gripper=-1.0) == [0.5, 0.0, -0.5, 0.0, 0.0, 0.0, -1.0]
        assert cmd["age_s"] < 1.0 and cmd["connected"] is True

        ws.send_json({"type": "done", "outcome": "success"})
        assert wait_for(lambda: pool.command(ticket)["done"], what="done") == "success"
    # the page left: the robot hears it at once
    assert wait_for(lambda: not pool.command(ticket)["connected"], what="the disconnect")
    assert pool.stats()["experts"] == 0 and pool.stats()["disconnects"] == 1


def test_a_second_page_beyond_the_count_gets_an_error(client, pool):
    with client.websocket_connect(f"/ws?token={TOKEN}") as first:
        assert first.receive_json()["type"] == "hello"
        with client.websocket_connect(f"/ws?token={TOKEN}") as second:
            err = second.receive_json()
            assert err["type"] == "error" and "experts.count=1" in err["message"]
            with pytest.raises(WebSocketDisconnect) as exc:
                second.receive_json()
            assert exc.value.code == 1008
        assert pool.stats()["experts"] == 1
        assert recv_until(first, view_in("idle"))["type"] == "view"  # the first page is unaffected


def test_an_oracle_pool_takes_no_page():
    with TestClient(make_app(ExpertPool(kind="oracle"), TOKEN)) as c, c.websocket_connect(f"/ws?token={TOKEN}") as ws:
        err = ws.receive_json()
        assert err["type"] == "error" and "experts.kind=oracle" in err["message"]
        with pytest.raises(WebSocketDisconnect) as exc:
            ws.receive_json()
        assert exc.value.code == 1008


@pytest.mark.parametrize(
    ("message", "named"),
    [
        ("not json", "'not json'"),
        ("[1, 2]", "JSON object"),
        ('{"seq": 1}', "no 'type'"),
        ('{"type": "dance"}', "'dance'"),
        ('{"type": "input", "seq": "x"}', "seq='x'"),
        ('{"type": "input", "seq": -2}', "seq=-2"),
        ('{"type": "input", "seq": true}', "seq=True"),
        ('{"type": "input", "seq": 1, "keys": "ArrowUp"}', "keys='ArrowUp'"),
        ('{"type": "input", "seq": 1, "axes": [0, "left"]}', "axes.1='left'"),
        ('{"type": "input", "seq": 1, "axes": [NaN]}', "axes.0=nan"),
        ('{"type": "input", "seq": 1, "gripper": 3}', "gripper=3"),
        ('{"type": "done", "outcome": "maybe"}', "outcome='maybe'"),
    ],
)
def test_malformed_messages_are_answered_and_the_socket_stays_usable(client, pool, message, named):
    with client.websocket_connect(f"/ws?token={TOKEN}") as ws:
        ws.receive_json()
        ticket = pool.request("robot-0", margin=1.0)
        ws.send_text(message)
        err = recv_until(ws, lambda m: m["type"] == "error")
        assert named in err["message"], err["message"]
        ws.send_json({"type": "engage"})
        recv_until(ws, view_in("driving"))
        ws.send_json({"type": "input", "seq": 0, "keys": ["ArrowLeft"]})
        wait_for(lambda: pool.command(ticket)["seq"] == 0, what="the input after the error")
        assert pool.command(ticket)["action"][:2] == [0.0, 0.5]


def test_binary_messages_and_engage_without_a_robot_are_answered(client):
    with client.websocket_connect(f"/ws?token={TOKEN}") as ws:
        ws.receive_json()
        ws.send_bytes(b"\x00")
        assert "binary" in recv_until(ws, lambda m: m["type"] == "error")["message"]
        ws.send_json({"type": "engage"})
        assert "no robot" in recv_until(ws, lambda m: m["type"] == "error")["message"]
        ws.send_json({"type": "input", "seq": 1, "keys": []})  # idle input: ignored, no error
        assert recv_until(ws, view_in("idle"))["state"] == "idle"


def test_parse_message_types():
    msg = parse_message(json.dumps({"type": "input", "seq": 5, "keys": ["ArrowUp"], "extra": 1}))
    assert (msg.type, msg.seq, msg.keys, msg.axes, msg.gripper) == ("input", 5, ["ArrowUp"], [], 1.0)
    assert parse_message('{"type": "done", "outcome": "failure"}').outcome == "failure"
    with pytest.raises(ValueError, match="longer than"):
        parse_message(json.dumps({"type": "input", "seq": 1, "keys": ["x" * 5000]}))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [({"token": ""}, "token"), ({"rate_hz": 0}, "rate_hz=0"), ({"speed": 2.0}, "speed=2.0")],
)
def test_make_app_validates(kwargs, match):
    args = {"token": TOKEN} | kwargs
    with pytest.raises(ValueError, match=match):
        make_app(ExpertPool(kind="human"), **args)


def test_teleop_server_serves_on_a_free_port_and_stops():
    pool = ExpertPool(kind="human")
    with TeleopServer(make_app(pool, TOKEN)) as server:
        assert server.port > 0
        assert server.url(TOKEN, person="a b") == f"http://127.0.0.1:{server.port}/?token={TOKEN}&person=a%20b"
        assert httpx.get(f"http://127.0.0.1:{server.port}/healthz").json() == {"ok": True}
        assert httpx.get(server.url(TOKEN)).status_code == 200
        port = server.port
    with pytest.raises(httpx.ConnectError):
        httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=1.0)


def test_stopping_the_server_closes_open_sockets_and_their_people_leave():
    from websockets.sync.client import connect

    pool = ExpertPool(kind="human", count=2)
    server = TeleopServer(make_app(pool, TOKEN)).start()
    try:
        with connect(f"ws://127.0.0.1:{server.port}/ws?token={TOKEN}&person=ada", open_timeout=5) as ws:
            assert json.loads(ws.recv(timeout=5))["type"] == "hello"
            assert pool.stats()["experts"] == 1
            t0 = time.monotonic()
            server.stop()
            took = time.monotonic() - t0
            assert took < 3.0, f"stop took {took:.2f} s"
            assert pool.stats()["experts"] == 0
    finally:
        server.stop()
