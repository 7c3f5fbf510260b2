"""The browser teleoperation page: a person joins the expert pool as long as their page is connected.

:func:`make_app` builds the FastAPI app, :class:`TeleopServer` serves it with uvicorn in a daemon thread. Routes:

* ``GET /?token=T``: the page (``static/teleop.html``); a wrong or missing token gets 403.
* ``GET /healthz``: ``{"ok": true}``, no token.
* ``WS /ws?token=T&person=NAME``: a wrong token is refused (close code 1008) before anything joins. Connected, the
  page is one human expert (``pool.join``) until it disconnects, for any reason (``pool.leave``: a robot it held
  hears ``connected: False``).

Server to page, first ``{"type": "hello", "expert", "person", "rate_hz"}``, then every ``1 / rate_hz`` seconds a
``view``: ``{"type": "view", "expert", "state": "idle" | "asked" | "driving", "ticket", "robot", "waiting",
"status", "frame", "margin", "context"}`` from ``pool.view``. ``frame`` is the robot's JPEG as base64, sent only
when it changed since the last view of the same ticket (null otherwise: the page keeps the last one; a new ticket
or ``idle`` clears it). Non-finite numbers (an unknown margin is ``-inf``) are sent as null.

Page to server (JSON text): ``{"type": "engage"}`` (take over the offered robot), ``{"type": "input", "seq": n,
"keys": [KeyboardEvent.code...], "axes": [...], "buttons": [...], "gripper": 1 | -1}`` (mapped by
:func:`~tdagger_dist.experts.keys.input_to_action`, then ``pool.send(expert, action=..., seq=n)``),
``{"type": "done", "outcome": "success" | "failure"}``. A malformed message is answered with ``{"type": "error",
"message"}`` naming the bad value; the socket stays open.

``pool`` is anything with :class:`~tdagger_dist.experts.pool.ExpertPool`'s page-side methods (``join``, ``leave``,
``view``, ``send``): the pool itself, in-process, or a wrapper of a remote one with the same method names. Its
methods are called in a worker thread, so a blocking remote call never stalls the event loop.
"""

from __future__ import annotations

import base64
import contextlib
import itertools
import json
import logging
import math
import secrets
import socket
import threading
import time
from importlib import resources
from typing import Annotated, Any, Literal, Protocol
from urllib.parse import quote

import anyio
import uvicorn
from fastapi import FastAPI, WebSocket
from fastapi.responses import HTMLResponse, JSONResponse
from pydantic import BaseModel, ConfigDict, Field, StrictInt, TypeAdapter, ValidationError
from starlette.concurrency import run_in_threadpool

from tdagger_dist.experts.keys import input_to_action

log = logging.getLogger(__name__)

#: Close code for a refused socket (policy violation: a wrong token, or the pool takes no more people).
POLICY_VIOLATION = 1008
#: The longest person name kept (characters).
MAX_PERSON = 64
#: The longest message accepted from a page (characters); the input message is about 200.
MAX_MESSAGE = 4096

_HEADERS = {"Cache-Control": "no-store", "Referrer-Policy": "no-referrer", "X-Frame-Options": "DENY"}


class PagePool(Protocol):
    """The page side of an expert pool (:class:`~tdagger_dist.experts.pool.ExpertPool`'s method names)."""

    def join(self, person: str = "") -> str:
        """A new human expert's id; raises ValueError when the pool takes no (more) people."""

    def leave(self, expert: str) -> None:
        """The person's page closed."""

    def view(self, expert: str) -> dict[str, Any]:
        """What the page shows."""

    def send(
        self, expert: str, *, action: list[float] | None = None, seq: int = -1, engage: bool = False,
        done: str | None = None,
    ) -> bool:  # fmt: skip
        """A person's input; False when they hold no robot."""


class _Message(BaseModel):
    model_config = ConfigDict(extra="ignore")


class EngageMessage(_Message):
    """Take over the offered robot (key Space)."""

    type: Literal["engage"]


class InputMessage(_Message):
    """The held keys and gamepad state; ``seq`` increases per message (the robot echoes the last it applied)."""

    type: Literal["input"]
    seq: Annotated[StrictInt, Field(ge=0)]
    keys: Annotated[list[str], Field(max_length=32)] = []
    axes: Annotated[list[Annotated[float, Field(allow_inf_nan=False)]], Field(max_length=16)] = []
    buttons: Annotated[list[float | bool], Field(max_length=32)] = []
    gripper: Annotated[float, Field(ge=-1.0, le=1.0)] = 1.0


class DoneMessage(_Message):
    """The person ends the takeover (keys ``s`` / ``f``)."""

    type: Literal["done"]
    outcome: Literal["success", "failure"]


PageMessage = Annotated[EngageMessage | InputMessage | DoneMessage, Field(discriminator="type")]
_MESSAGE = TypeAdapter(PageMessage)


def parse_message(text: str) -> EngageMessage | InputMessage | DoneMessage:
    """A page's message; raises ValueError naming the bad value."""
    if len(text) > MAX_MESSAGE:
        raise ValueError(f"message of {len(text)} characters is longer than {MAX_MESSAGE}")
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"message is not JSON ({exc.msg}): {text[:80]!r}") from None
    if not isinstance(data, dict):
        raise ValueError(f"message must be a JSON object, got {type(data).__name__}: {text[:80]!r}")
    if "type" not in data:
        raise ValueError(f"message has no 'type' (one of 'engage', 'input', 'done'): {text[:80]!r}")
    try:
        return _MESSAGE.validate_python(data)
    except ValidationError as exc:
        raise ValueError(_describe(exc)) from None


def _describe(exc: ValidationError) -> str:
    parts = []
    for err in exc.errors(include_url=False):
        loc = ".".join(str(p) for p in err["loc"][1:]) or "type"  # loc[0] is the union's tag
        parts.append(f"{loc}={err.get('input')!r}: {err['msg']}")
    return "; ".join(parts)


def _jsonable(value: Any) -> Any:
    """``value`` as strict JSON: non-finite floats as None, tuples as lists, numpy scalars as Python numbers."""
    if isinstance(value, bool) or value is None or isinstance(value, str | int):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if hasattr(value, "tolist"):  # numpy scalars and arrays
        return _jsonable(value.tolist())
    return str(value)


def new_token() -> str:
    """A fresh page token (192 random bits, URL-safe)."""
    return secrets.token_urlsafe(24)


def _token_ok(given: str | None, token: str) -> bool:
    return given is not None and secrets.compare_digest(given.encode(), token.encode())


def load_page() -> str:
    """The page's HTML (package data ``tdagger_dist/experts/static/teleop.html``)."""
    return resources.files("tdagger_dist.experts").joinpath("static/teleop.html").read_text(encoding="utf-8")


def make_app(
    pool: PagePool, token: str, *, rate_hz: float = 10.0, person_prefix: str = "person", speed: float = 0.5
) -> FastAPI:
    """The teleoperation app over ``pool`` (see the module docstring), guarded by ``token``.

    ``rate_hz``: views pushed to each page per second (the page sends held input at the same rate). A page that
    names no person is called ``{person_prefix}-{n}``. ``speed`` in (0, 1]: a held key's fraction of the
    controller's largest step (:func:`~tdagger_dist.experts.keys.input_to_action`).
    """
    if not isinstance(token, str) or not token:
        raise ValueError("token must be a non-empty string")
    if not (isinstance(rate_hz, int | float) and math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz={rate_hz!r} must be a positive number of views per second")
    input_to_action([], gripper=1.0, speed=speed)  # validates speed
    period, expected = 1.0 / float(rate_hz), token
    page = load_page()
    anonymous = itertools.count()
    app = FastAPI(title="tdagger teleoperation", docs_url=None, redoc_url=None, openapi_url=None)

    @app.get("/healthz")
    async def healthz() -> JSONResponse:
        return JSONResponse({"ok": True})

    @app.get("/")
    async def index(token: str | None = None) -> HTMLResponse:
        if not _token_ok(token, expected):
            return HTMLResponse("<!doctype html><title>403</title><p>forbidden: wrong or missing token</p>", 403)
        return HTMLResponse(page, headers=_HEADERS)

    @app.websocket("/ws")
    async def ws(websocket: WebSocket, token: str | None = None, person: str = "") -> None:
        if not _token_ok(token, expected):
            log.warning("teleop: refused a socket with a wrong token from %s", websocket.client)
            await websocket.close(code=POLICY_VIOLATION)
            return
        await websocket.accept()
        name = person.strip()[:MAX_PERSON] or f"{person_prefix}-{next(anonymous)}"
        try:
            with anyio.CancelScope(shield=True):  # a person who joined always leaves (the finally below)
                expert = await run_in_threadpool(pool.join, name)
        except ValueError as exc:
            log.info("teleop: %s cannot join: %s", name, exc)
            await websocket.send_json({"type": "error", "message": str(exc)})
            await websocket.close(code=POLICY_VIOLATION, reason="cannot join")
            return
        log.info("teleop: %s joined as %s", name, expert)
        lock = anyio.Lock()

        async def send(message: dict[str, Any]) -> None:
            async with lock:
                await websocket.send_text(json.dumps(message, allow_nan=False))

        async def push(scope: anyio.CancelScope) -> None:
            try:
                await _push(send, expert)
            except Exception as exc:  # the socket closed under it, or the pool failed
                log.info("teleop: %s's views ended by %r", expert, exc)
            scope.cancel()

        peer_left = False
        try:
            await send({"type": "hello", "expert": expert, "person": name, "rate_hz": float(rate_hz)})
            async with anyio.create_task_group() as tg:
                tg.start_soon(push, tg.cancel_scope)
                try:
                    await _receive(websocket, send, expert)
                    peer_left = True
                except Exception as exc:
                    log.info("teleop: %s's input ended by %r", expert, exc)
                tg.cancel_scope.cancel()
            if not peer_left:  # the server side ended it: tell the page
                with contextlib.suppress(Exception):
                    await websocket.close(code=1011, reason="server error")
        finally:
            with anyio.CancelScope(shield=True):
                await run_in_threadpool(pool.leave, expert)
            log.info("teleop: %s (%s) left", name, expert)

    async def _push(send: Any, expert: str) -> None:
        last_ticket, last_frame = None, None
        while True:
            view = await run_in_threadpool(pool.view, expert)
            ticket, frame = view.get("ticket"), view.get("frame")
            if ticket != last_ticket:
                last_ticket, last_frame = ticket, None
            sent = None
            if frame is not None and frame != last_frame:
                sent, last_frame = base64.b64encode(frame).decode("ascii"), frame
            await send(
                {
                    "type": "view",
                    "expert": expert,
                    "state": view.get("state", "idle"),
                    "ticket": ticket,
                    "robot": view.get("robot"),
                    "waiting": view.get("waiting", 0),
                    "status": _jsonable(view.get("status") or {}),
                    "frame": sent,
                    "margin": _jsonable(view.get("margin")),
                    "context": _jsonable(view.get("context") or {}),
                }
            )
            await anyio.sleep(period)

    async def _receive(websocket: WebSocket, send: Any, expert: str) -> None:
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                return
            text = message.get("text")
            try:
                if text is None:
                    raise ValueError("binary messages are not accepted: send JSON text")
                await _apply(parse_message(text), send, expert)
            except ValueError as exc:
                await send({"type": "error", "message": str(exc)})

    async def _apply(msg: EngageMessage | InputMessage | DoneMessage, send: Any, expert: str) -> None:
        if isinstance(msg, EngageMessage):
            if not await run_in_threadpool(pool.send, expert, engage=True):
                await send({"type": "error", "message": "no robot is offered to take over: wait for one to ask"})
        elif isinstance(msg, InputMessage):
            action = input_to_action(msg.keys, msg.axes, msg.buttons, gripper=msg.gripper, speed=speed)
            await run_in_threadpool(pool.send, expert, action=action, seq=msg.seq)
        else:
            if not await run_in_threadpool(pool.send, expert, done=msg.outcome):
                await send({"type": "error", "message": f"done={msg.outcome!r}: no robot is held"})

    return app


class TeleopServer:
    """Serve ``app`` with uvicorn in a daemon thread; ``port=0`` picks a free port (read :attr:`port`).

    :meth:`start` returns once the server accepts connections (raises RuntimeError if it could not start within
    ``start_timeout_s`` seconds); :meth:`stop` shuts it down (open sockets are closed, their people leave). A context
    manager: ``with TeleopServer(app) as server: ...``. Bind to 127.0.0.1 (the default) unless the token is the only
    guard you want on a network.
    """

    def __init__(self, app: FastAPI, host: str = "127.0.0.1", port: int = 0, *, start_timeout_s: float = 10.0) -> None:
        self.app, self.host, self.start_timeout_s = app, host, start_timeout_s
        self.port = int(port)
        self._server: uvicorn.Server | None = None
        self._thread: threading.Thread | None = None

    def start(self) -> TeleopServer:
        """Bind, serve in a daemon thread, and return once serving."""
        if self._thread is not None:
            raise RuntimeError("this TeleopServer is already started")
        sock = socket.socket(socket.AF_INET6 if ":" in self.host else socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((self.host, self.port))
        self.port = sock.getsockname()[1]
        config = uvicorn.Config(
            self.app, log_level="warning", access_log=False, timeout_graceful_shutdown=2, lifespan="off"
        )
        self._server = server = uvicorn.Server(config)
        self._thread = threading.Thread(
            target=server.run, kwargs={"sockets": [sock]}, name=f"teleop-{self.port}", daemon=True
        )
        self._thread.start()
        deadline = time.monotonic() + self.start_timeout_s
        while not server.started:
            if not self._thread.is_alive():
                sock.close()
                self._server, self._thread = None, None
                raise RuntimeError(f"the teleoperation server on {self.host}:{self.port} exited while starting")
            if time.monotonic() > deadline:
                self.stop()
                sock.close()
                raise RuntimeError(f"the teleoperation server on {self.host}:{self.port} did not start in "
                                   f"{self.start_timeout_s} s")  # fmt: skip
            time.sleep(0.01)
        log.info("teleop: serving on http://%s:%d/", self.host, self.port)
        return self

    def url(self, token: str, person: str = "") -> str:
        """The page's address with ``token`` (and ``person``, when given) in its query."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        query = f"token={quote(token, safe='')}" + (f"&person={quote(person, safe='')}" if person else "")
        return f"http://{host}:{self.port}/?{query}"

    def stop(self, timeout_s: float = 5.0) -> None:
        """Shut the server down and wait up to ``timeout_s`` seconds for its thread (idempotent)."""
        if self._server is not None:
            self._server.should_exit = True
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                log.warning("teleop: the server thread did not end within %s s", timeout_s)
        self._server, self._thread = None, None

    def __enter__(self) -> TeleopServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
