"""The web view's server: HTTP for the page's own files, a WebSocket (/ws) for snapshots and commands.

It runs an asyncio loop in its own thread beside the ground station's event loop, which it never touches:

* The GCS loop hands over snapshots through a `LatestSlot` (one reference assignment, atomic under the GIL):
  it never waits on the server, and the server only ever sees the latest snapshot.
* Each client has one feeding task that sends the latest snapshot when it is newer than the last one sent and
  the client has acknowledged all but at most `WINDOW - 1` of those sent (the page acknowledges each one once it
  has drawn it: `{"type": "ack"}`; one unanswered for `ACK_TIMEOUT_S` is given up on).  Meanwhile newer
  snapshots replace each other in the slot, so a slow client (a busy browser) gets fewer updates (the ones in
  between are dropped, and counted), never a queue of stale ones, and never delays anybody else.
* `wants_snapshot()` tells the GCS whether any client has taken the latest snapshot: with no page open, or the
  latest still waiting for every page's window, none is built.  `publish()` puts one and wakes the feeders.
* Commands from a page go the other way through a `collections.deque` (thread-safe append/popleft) that the GCS
  loop drains on its own turn (`WebView.tick`).  Only a message carrying the token printed at start may command;
  any other is refused with a one-line reply, and counted.

websockets (asyncio, no dependencies of its own) serves both: the page's few static files are answered from
`process_request` before the WebSocket handshake, so one port, one library and one thread do it all.
"""
from __future__ import annotations

import asyncio
import hmac
import http
import json
import threading
from collections import deque
from collections.abc import Callable
from pathlib import Path

from gcs.web import WebError
from link.transport import TransportError, parse_host_port
from websockets.asyncio.server import ServerConnection, serve
from websockets.datastructures import Headers
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

STATIC_DIR = Path(__file__).with_name("static")
STATIC_FILES = {"/": "index.html", "/index.html": "index.html", "/app.js": "app.js", "/style.css": "style.css"}
CONTENT_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                 ".css": "text/css; charset=utf-8"}
MAX_CLIENT_MESSAGE = 4096  # bytes: a command or a replay control is a few dozen
COMMANDS = ("land", "hold", "rtl")
WINDOW = 2  # snapshots sent to a client and not yet acknowledged, at most
ACK_TIMEOUT_S = 2.0  # an acknowledgement this late is taken as lost


def parse_web_address(text: str) -> tuple[str, int]:
    """'[HOST:]PORT' -> (host, port); the host defaults to 127.0.0.1 (never every interface unless asked)."""
    try:
        full = text if ":" in text else f":{text}"
        return parse_host_port(f"127.0.0.1{full}" if full.startswith(":") else full)
    except TransportError as exc:
        raise WebError(f"bad --web address {text!r}: {exc} (expected [HOST:]PORT)") from None


class LatestSlot:
    """A single-value mailbox: `put` replaces, `get` returns (sequence number, value).  Lock-free: the pair is
    one tuple, published by one reference assignment."""

    def __init__(self) -> None:
        self._item: tuple[int, object] = (0, None)

    def put(self, value: object) -> None:
        self._item = (self._item[0] + 1, value)  # only the GCS thread puts

    def get(self) -> tuple[int, object]:
        return self._item


class WebServer:
    """Serves the page and feeds every client the latest snapshot from `slot`.

    encode(snapshot, client) -> bytes | str turns a snapshot into the message for one client; `client` is that
    client's own dict, for the encoder to remember what it already sent (see snapshot.Encoder).  Commands
    with the right token are queued in `commands` for the GCS thread (token None: read-only, every command
    refused).  on_control(msg) takes a replay's play/pause/speed/seek (no token: it moves only the view).
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 0, *, encode: Callable[[object, dict], str],
                 token: str | None = None, rate_hz: float = 20.0,
                 on_control: Callable[[dict], None] | None = None, ack_timeout_s: float = ACK_TIMEOUT_S) -> None:
        self.host, self.port = host, port
        self.slot = LatestSlot()
        self.commands: deque[str] = deque(maxlen=64)
        self._encode = encode
        self.token = token
        self.rate_hz = rate_hz
        self.ack_timeout_s = ack_timeout_s
        self.on_control = on_control
        self.counters = {"clients": 0, "sent": 0, "dropped": 0, "refused": 0, "bad_messages": 0, "commands": 0}
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._static = {path: (STATIC_DIR / name).read_bytes() for path, name in STATIC_FILES.items()}
        self._tasks: set[asyncio.Task] = set()
        self._hungry: set[int] = set()  # ids of the clients that have the latest snapshot (server thread writes)
        self._wakes: set[asyncio.Event] = set()

    def wants_snapshot(self) -> bool:
        """(GCS thread) A client has taken the slot's latest snapshot (len() of a set: atomic): a newer one is
        worth building; while every client still has one to take, none is."""
        return len(self._hungry) > 0

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    # ---- lifecycle ---------------------------------------------------------------------------------
    def start(self) -> "WebServer":
        self._thread = threading.Thread(target=self._run, name="swarm-gcs-web", daemon=True)
        self._thread.start()
        self._ready.wait(10.0)
        if self._error is not None:
            raise WebError(f"cannot serve the web view on {self.host}:{self.port}: "
                           f"{getattr(self._error, 'strerror', None) or self._error}")
        if not self._ready.is_set():
            raise WebError("the web view did not start within 10 s")
        return self

    def close(self) -> None:
        if self._loop is not None and self._stop is not None and self._thread is not None:
            try:
                self._loop.call_soon_threadsafe(self._stop.set)
            except RuntimeError:  # the loop already ended
                pass
            self._thread.join(5.0)
        self._loop = None

    def __enter__(self) -> "WebServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def _run(self) -> None:
        try:
            asyncio.run(self._main())
        except BaseException as exc:  # reported by start(), or ends the thread quietly after it
            self._error = exc
            self._ready.set()

    async def _main(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        server = await serve(self._client, self.host, self.port, process_request=self._http,
                             max_size=MAX_CLIENT_MESSAGE, write_limit=2 ** 18, ping_interval=None,
                             server_header=None)
        self.port = server.sockets[0].getsockname()[1]
        self._ready.set()
        await self._stop.wait()
        for t in list(self._tasks):
            t.cancel()
        server.close(close_connections=True)
        try:
            await asyncio.wait_for(server.wait_closed(), 2.0)  # a client that never answers the close: leave it
        except TimeoutError:
            pass

    # ---- HTTP --------------------------------------------------------------------------------------
    def _http(self, connection: ServerConnection, request: Request) -> Response | None:
        path = request.path.split("?", 1)[0].split("#", 1)[0]
        if path == "/ws":
            return None  # the WebSocket handshake
        body = self._static.get(path)
        if body is None:
            return connection.respond(http.HTTPStatus.NOT_FOUND, "not found\n")
        name = STATIC_FILES[path]
        headers = Headers([("Content-Type", CONTENT_TYPES[Path(name).suffix]), ("Content-Length", str(len(body))),
                           ("Cache-Control", "no-store"), ("X-Content-Type-Options", "nosniff")])
        return Response(200, "OK", headers, body)

    # ---- WebSocket ---------------------------------------------------------------------------------
    async def _client(self, ws: ServerConnection) -> None:
        self.counters["clients"] += 1
        flow = {"unacked": 0, "sent_at": 0.0, "wake": asyncio.Event()}  # shared with its feeding task
        feed = asyncio.create_task(self._feed(ws, flow))
        self._tasks.add(feed)
        try:
            await ws.send(json.dumps({"type": "hello", "commands": self.token is not None,
                                      "command_names": list(COMMANDS) if self.token is not None else []}))
            async for raw in ws:
                await self._on_message(ws, raw, flow)
        except ConnectionClosed:
            pass
        finally:
            feed.cancel()
            self._tasks.discard(feed)
            self._hungry.discard(id(flow))
            self.counters["clients"] -= 1

    async def _feed(self, ws: ServerConnection, flow: dict) -> None:
        last = 0
        client: dict = {}  # what this client already has (the encoder's)
        period = 1.0 / self.rate_hz
        loop = asyncio.get_running_loop()
        me = id(flow)
        wake = flow["wake"]
        self._wakes.add(wake)
        try:
            while True:
                wake.clear()
                seq, snap = self.slot.get()
                if flow["unacked"] >= WINDOW and loop.time() - flow["sent_at"] > self.ack_timeout_s:
                    flow["unacked"] = 0  # an acknowledgement lost (or a client that never sends them)
                if flow["unacked"] < WINDOW and seq != last and snap is not None:
                    if last and seq > last + 1:
                        self.counters["dropped"] += seq - last - 1
                    data = self._encode(snap, client)
                    last = seq
                    self._hungry.add(me)  # it has the latest: the GCS may build the next
                    flow["unacked"] += 1
                    flow["sent_at"] = loop.time()
                    await ws.send(data)  # a slow client waits here alone; the slot keeps only the latest
                    self.counters["sent"] += 1
                    continue
                if seq == last:
                    self._hungry.add(me)
                else:
                    self._hungry.discard(me)  # a newer one waits for this client's window: none more to build
                try:  # until a snapshot is published or acknowledged (or, at the latest, a period)
                    await asyncio.wait_for(wake.wait(), period)
                except TimeoutError:
                    pass
        except (ConnectionClosed, asyncio.CancelledError):
            pass
        finally:
            self._hungry.discard(me)
            self._wakes.discard(wake)

    def publish(self, value: object) -> None:
        """(any thread) Put a snapshot into the slot and wake the clients' feeding tasks."""
        self.slot.put(value)
        loop = self._loop
        if loop is not None:
            try:
                loop.call_soon_threadsafe(self._wake_all)
            except RuntimeError:  # the loop has ended
                pass

    def _wake_all(self) -> None:
        for w in self._wakes:
            w.set()

    async def _on_message(self, ws: ServerConnection, raw, flow: dict) -> None:
        try:
            msg = json.loads(raw)
            if not isinstance(msg, dict):
                raise ValueError
            kind = msg.get("type")
        except (ValueError, TypeError):
            self.counters["bad_messages"] += 1
            await ws.send(json.dumps({"type": "reply", "ok": False, "text": "bad message (JSON object expected)"}))
            return
        if kind == "ack":
            flow["unacked"] = max(0, flow["unacked"] - 1)
            flow["wake"].set()
        elif kind == "command":
            await ws.send(json.dumps(self._command(msg)))
        elif kind == "control" and self.on_control is not None:
            try:
                self.on_control(msg)
            except (ValueError, TypeError, KeyError) as exc:
                self.counters["bad_messages"] += 1
                await ws.send(json.dumps({"type": "reply", "ok": False, "text": f"bad control: {exc}"}))
        else:
            self.counters["bad_messages"] += 1
            await ws.send(json.dumps({"type": "reply", "ok": False, "text": f"unknown message type {kind!r}"[:120]}))

    def _command(self, msg: dict) -> dict:
        name = msg.get("command")
        if self.token is None:
            self.counters["refused"] += 1
            return {"type": "reply", "ok": False, "text": "refused: this view is read-only (no commands)"}
        token = msg.get("token")
        if not isinstance(token, str) or not hmac.compare_digest(token.encode(), self.token.encode()):
            self.counters["refused"] += 1
            return {"type": "reply", "ok": False, "command": name if isinstance(name, str) else None,
                    "text": "refused: a command needs the token swarm-gcs printed at start"}
        if name not in COMMANDS:
            self.counters["bad_messages"] += 1
            return {"type": "reply", "ok": False, "text": f"unknown command {str(name)[:40]!r}; "
                                                          f"commands: {', '.join(COMMANDS)}"}
        self.counters["commands"] += 1
        self.commands.append(name)
        return {"type": "reply", "ok": True, "command": name, "text": f"{name}: sent to the ground station"}
