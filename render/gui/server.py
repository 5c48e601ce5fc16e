"""The pose editor's server: static page, websocket protocol, solver and export threads.

One port serves everything: ``GET /`` the page (``static/index.html``, the bundled three.js app
``static/app.js``), ``/ws`` the websocket, ``/download/<token>/<file>`` exports. Nothing is
fetched from anywhere else (the page's Content-Security-Policy says so too). It binds
127.0.0.1 by default; who may connect (Host and Origin checks, the launch token that the page's
URL carries and the websocket must present) is `jaxhand.render.gui.access`.

**Protocol.** Client to server: JSON text messages ``{"type": ..., "seq": n, ...}`` (see
`jaxhand.render.gui.session` for the editing messages, plus ``export`` and ``hello``), at most
`MAX_MESSAGE_BYTES` each (a longer one closes the connection, code 1009); ``seq``, when given,
is an integer in [0, 2**53]. Server to client: JSON text (``init``, ``notice``, ``error``,
``ack``, ``export``; always strict JSON, never NaN) and binary frames, each
``uint32 n | n bytes of JSON header | padding to 4 | float32 payload`` (little endian):

- ``faces`` (once per connection): uint32 (F, 3) triangles;
- ``frame``: float32 vertices (V, 3), normals (V, 3) and the 25 keypoints (25, 3) [m], the
  header holding the angles, pins, τ̂, keys, ``ack`` (the last ``seq`` applied) and the solve time.

**Live and fair.** Messages are drained from the socket as they come; those waiting are applied
in order (at most `MAX_BATCH` of them, or `BATCH_SECONDS` of work, per turn) and only the
resulting state is solved, so a burst of slider moves costs one solve and a flood from one page
cannot hold the event loop for long. Each page has at most one solve in flight, and the solver
(`EditorModel`, compiled once, mask as data) runs on one worker thread shared first come, first
served. Exports run on their own worker (`jaxhand.render.gui.exports`), one at a time per page,
with limits on size, frames and duration. At most `MAX_CONNECTIONS` pages are served at once; a
page's state is freed when it leaves.
"""

from __future__ import annotations

import argparse
import asyncio
import concurrent.futures
import functools
import gc
import http
import itertools
import json
import logging
import mimetypes
import os
import socket
import struct
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from jaxhand.skeleton import DOF_NAMES, KEYPOINT_NAMES, N_DOF

from .access import AccessPolicy, exposure_warning, is_wildcard, new_token
from .exports import (
    DOWNLOAD_CHUNK,
    EXPORT_FORMATS,
    MAX_EXPORT_FRAMES,
    MAX_EXPORT_SECONDS,
    MAX_EXPORT_SIZE,
    Download,
    Downloads,
    ExportCancelled,
    Exporter,
    export_job,
)
from .fields import ProtocolError, short
from .model import EditorModel, Posed, keypoint_bones
from .session import MODES, PRESETS, SESSION_FORMAT, SESSION_VERSION, TAU_SLIDER, Session, dof_groups, dof_label

log = logging.getLogger("jaxhand.render.gui")

STATIC = Path(__file__).resolve().parent / "static"
STATIC_FILES = frozenset(p.name for p in STATIC.iterdir() if p.is_file() and not p.name.startswith("."))
"""The only files served (a request names one of these or gets 404; no path is resolved)."""
DEFAULT_PORT = 8765
PROTOCOL_VERSION = 2
MAX_MESSAGE_BYTES = 1 << 20
"""Largest websocket message a page may send (a session of 200 full keyframes is ~160 kB)."""
MAX_CONNECTIONS = 32
MAX_QUEUED = 64
"""Messages read ahead from one page's socket (then the socket is not read: TCP backpressure)."""
MAX_BATCH = 64
BATCH_SECONDS = 0.02
MAX_NOTICES = 5
"""Notices sent for one message (a session file can clamp hundreds of angles); then a count."""
MAX_SEQ = 2**53
MAX_LOGGED = 50
"""Warnings logged per page (the page gets every error; the log is not flooded)."""


def default_view(model: EditorModel) -> dict[str, Any]:
    """Looking at the palm of the rest hand from 2.2 hand lengths away, fingers up, a little oblique."""
    v = model.pose_vertices(np.zeros((1, N_DOF)))[0].astype(np.float64)
    lo, hi = v.min(axis=0), v.max(axis=0)
    centre = 0.5 * (lo + hi)
    size = float(np.linalg.norm(hi - lo))
    rest = np.asarray(model.hand.skeleton.rest_rotations[0], np.float64)  # wrist frame in the world
    side, along, palmar = rest[:, 0], rest[:, 1], rest[:, 2]
    view = palmar + 0.35 * side + 0.25 * along
    eye = centre + 1.1 * size * view / np.linalg.norm(view)
    return {"position": eye.tolist(), "target": centre.tolist(), "up": along.tolist(), "fov": 40.0}


def dumps(obj: Any) -> str:
    """Strict JSON (``allow_nan=False``: NaN and inf are never sent)."""
    return json.dumps(obj, separators=(",", ":"), allow_nan=False)


def pack(header: dict[str, Any], *arrays: np.ndarray) -> bytes:
    """One binary message: ``uint32 len | JSON header | pad to 4 | arrays' bytes``."""
    head = dumps(header).encode()
    pad = (-(4 + len(head))) % 4
    return b"".join([struct.pack("<I", len(head)), head, b" " * pad] + [np.ascontiguousarray(a).tobytes() for a in arrays])


def unpack(data: bytes) -> tuple[dict[str, Any], memoryview]:
    """Inverse of `pack`: the header and the payload bytes."""
    (n,) = struct.unpack_from("<I", data, 0)
    head = json.loads(bytes(data[4 : 4 + n]))
    start = 4 + n + ((-(4 + n)) % 4)
    return head, memoryview(data)[start:]


def check_seq(seq: Any) -> int | None:
    """A message's ``seq``: None or an integer in [0, 2**53] (NaN, floats, huge integers refused)."""
    if seq is None or (isinstance(seq, int) and not isinstance(seq, bool) and 0 <= seq <= MAX_SEQ):
        return seq
    raise ProtocolError(f"seq must be an integer in [0, 2**53], got {short(seq)}")


class _Client:
    """One page's connection: its session, its export, its share of the log."""

    def __init__(self, ws, session: Session):
        self.ws, self.session = ws, session
        self.peer = ws.remote_address
        self.export: concurrent.futures.Future | None = None
        self.cancel = threading.Event()
        self.logged = 0

    def warn(self, text: str) -> None:
        self.logged += 1
        if self.logged <= MAX_LOGGED:
            log.warning("client %s: %s", self.peer, text)
        elif self.logged == MAX_LOGGED + 1:
            log.warning("client %s: more warnings; not logged any more", self.peer)


class EditorServer:
    """The editor's server (see the module docstring).

    **Arguments:**

    - `model`: an `EditorModel` (default: one for `load_default_hand()`; compiling it takes a
      few seconds, once).
    - `host`, `port`: where to listen (port 0 picks a free port; see `port` once started).
    - `token`: the launch token the websocket must present (default: a fresh random one).
    - `allowed_hosts`: more Host names to accept (e.g. this machine's DNS name when bound to
      ``0.0.0.0``); see `jaxhand.render.gui.access`.
    - `max_connections`: pages served at once.
    - `freeze_gc`: at `start`, collect and then `gc.freeze()` what exists (the compiled model,
      JAX's caches: some 300k long-lived objects), so that later full collections visit only
      newer objects; otherwise one can hold every page for a few hundred milliseconds. The
      process's objects of that moment are then never collected as cycles.
    """

    def __init__(
        self,
        model: EditorModel | None = None,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        *,
        token: str | None = None,
        allowed_hosts: tuple[str, ...] = (),
        max_connections: int = MAX_CONNECTIONS,
        freeze_gc: bool = True,
    ):
        self.model = model if model is not None else EditorModel()
        self.host, self.port = host, port
        self.token = token or new_token()
        self.allowed_hosts = tuple(allowed_hosts)
        self.max_connections = max_connections
        self.freeze_gc = freeze_gc
        self.policy: AccessPolicy | None = None
        self._solver = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="jaxhand-gui-solve")
        self._downloads = Downloads()
        self._exporter = Exporter(self.model, self._downloads)
        self._render = self._exporter.render
        self._clients: dict[int, _Client] = {}
        self._tasks: set[asyncio.Task] = set()  # exports being awaited (held so they are not collected)
        self._ids = itertools.count()
        self._refused = 0
        self._server = None
        self.default_camera = default_view(self.model)
        self.solve_times: list[float] = []  # seconds per solved request, for the benchmark
        self.coalesced = 0  # messages applied without a solve of their own

    # ------------------------------------------------------------------ lifecycle

    async def start(self):
        from websockets.asyncio.server import serve

        if self.freeze_gc:
            gc.collect()
            gc.freeze()
        self._server = await serve(
            self._handle,
            self.host,
            self.port,
            process_request=self._http,
            max_size=MAX_MESSAGE_BYTES,
            max_queue=16,
            compression=None,
            server_header=None,
        )
        self.port = self._server.sockets[0].getsockname()[1]
        self.policy = AccessPolicy(self.host, self.port, self.token, self.allowed_hosts)
        return self

    @property
    def origin(self) -> str:
        """``http://127.0.0.1:PORT`` (or the bound address): where the page is served."""
        return self.policy.origin if self.policy else f"http://{self.host}:{self.port}"

    @property
    def url(self) -> str:
        """The page's URL, with the launch token (the link to print and to open)."""
        return f"{self.origin}/?token={self.token}"

    @property
    def ws_url(self) -> str:
        return f"ws://{self.origin.removeprefix('http://')}/ws?token={self.token}"

    @property
    def num_clients(self) -> int:
        return len(self._clients)

    def sessions(self) -> list[Session]:
        """The sessions of the pages connected now."""
        return [c.session for c in list(self._clients.values())]

    async def close(self):
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
        self._solver.shutdown(wait=False)
        self._exporter.close()
        self._downloads.close()

    # ------------------------------------------------------------------ HTTP

    async def _http(self, connection, request):
        from websockets.datastructures import Headers
        from websockets.http11 import Response

        path, _, query = request.path.partition("?")
        if self.policy is None:
            return self._plain(503, "the editor is starting")
        refusal = self.policy.refuse(request.headers, websocket=path == "/ws", query=query)
        if refusal is not None:
            self._refused += 1
            if self._refused <= MAX_LOGGED:
                log.warning("refused %s %s: %s", connection.remote_address, path[:80], refusal[1])
            return self._plain(*refusal)
        if path == "/ws":
            if len(self._clients) >= self.max_connections:
                return self._plain(503, f"too many editor pages open (at most {self.max_connections}); close one")
            return None
        if path in ("/", "/index.html"):
            path = "/index.html"
        if path.startswith("/download/"):
            parts = path.split("/")
            item = self._downloads.get(parts[2]) if len(parts) == 4 else None
            if item is None or parts[3] != item.name:
                return self._plain(404, "no such export (exports are kept for the last 32 requests)")
            return await self._download(connection, item)
        name = path[1:]
        if name not in STATIC_FILES:
            if name == "favicon.ico":
                return Response(204, "No Content", Headers([("Content-Length", "0")]), b"")
            return self._plain(404, f"not found: {path[:200]}")
        file = STATIC / name
        mime = mimetypes.guess_type(file.name)[0] or ("text/plain" if not file.suffix else "application/octet-stream")
        if file.suffix == ".js":
            mime = "text/javascript"
        headers = Headers(
            [("Content-Type", f"{mime}; charset=utf-8" if mime.startswith("text/") else mime)] + self.policy.page_headers()
        )
        return Response(200, "OK", headers, file.read_bytes())

    async def _download(self, connection, item: Download):
        """Send the export `item`, `DOWNLOAD_CHUNK` bytes at a time (an export may be hundreds of
        MB: read whole, then joined to the headers, it took twice its size in memory).

        The websockets handshake sends one `Response` whose body is bytes, so the headers and
        every chunk but the last are written to the connection here, each after the one before
        has drained; the last goes out as the handshake's own response, which ends it.
        """
        from websockets.datastructures import Headers
        from websockets.http11 import Response

        gone = "no such export (exports are kept for the last 32 requests)"
        try:
            file = await asyncio.to_thread(item.open)
        except OSError:  # evicted meanwhile
            return self._plain(404, gone)
        with file:
            size = os.fstat(file.fileno()).st_size
            headers = Headers(
                [("Content-Type", item.mime), ("Content-Disposition", f'attachment; filename="{item.name}"'),
                 ("Content-Length", str(size)), ("X-Content-Type-Options", "nosniff"), ("Cache-Control", "no-store")]
            )
            piece, left = Response(200, "OK", headers, b"").serialize(), size
            while left > 0:
                chunk = await asyncio.to_thread(file.read, min(DOWNLOAD_CHUNK, left))
                try:
                    if not chunk or connection.transport.is_closing():
                        raise ConnectionError("the file or the connection ended early")
                    connection.transport.write(piece)
                    await connection.drain()
                except ConnectionError:  # the page left (a reset reaches drain as ConnectionResetError)
                    connection.transport.abort()
                    return self._plain(404, gone)
                piece, left = chunk, left - len(chunk)
        return _rest_response()(200, "OK", headers, piece)

    @staticmethod
    def _plain(status: int, text: str):
        from websockets.datastructures import Headers
        from websockets.http11 import Response

        headers = Headers([("Content-Type", "text/plain; charset=utf-8"), ("X-Content-Type-Options", "nosniff")])
        return Response(status, http.HTTPStatus(status).phrase, headers, text.encode())

    # ------------------------------------------------------------------ websocket

    def _init_message(self) -> dict[str, Any]:
        m = self.model
        return {
            "type": "init",
            "protocol": PROTOCOL_VERSION,
            "session_format": SESSION_FORMAT,
            "session_version": SESSION_VERSION,
            "dofs": [
                {"name": n, "label": dof_label(n), "lower": float(m.lower[i]), "upper": float(m.upper[i])}
                for i, n in enumerate(DOF_NAMES)
            ],
            "groups": dof_groups(),
            "modes": list(MODES),
            "tau_range": [-TAU_SLIDER, TAU_SLIDER],
            "presets": list(PRESETS),
            "export_formats": list(EXPORT_FORMATS),
            "limits": {
                "message_bytes": MAX_MESSAGE_BYTES,
                "export_size": MAX_EXPORT_SIZE,
                "export_frames": MAX_EXPORT_FRAMES,
                "export_seconds": MAX_EXPORT_SECONDS,
            },
            "keypoints": list(KEYPOINT_NAMES),
            "bones": keypoint_bones().tolist(),
            "num_vertices": int(m.num_vertices),
            "num_faces": int(len(m.faces)),
            "camera": self.default_camera,
            "temperature": self.model.temperature,
        }

    async def _handle(self, ws):
        if len(self._clients) >= self.max_connections:  # handshakes that raced past the HTTP check
            await ws.close(1013, "too many editor pages open")
            return
        client = _Client(ws, Session(self.model.lower, self.model.upper, self.model.complete_theta))
        cid = next(self._ids)
        self._clients[cid] = client
        log.info("client %s connected", client.peer)
        loop = asyncio.get_running_loop()
        queue: asyncio.Queue = asyncio.Queue(MAX_QUEUED)

        async def reader():
            try:
                async for raw in ws:
                    await queue.put(raw)  # waits while the queue is full: the socket is not read
            except Exception as err:  # noqa: BLE001 - a dropped connection ends the session
                log.info("client %s: connection ended (%s)", client.peer, err)
            await queue.put(None)  # (not reached when cancelled: the handler has gone then)

        reading = asyncio.create_task(reader())
        try:
            await ws.send(dumps(self._init_message()))
            await ws.send(pack({"type": "faces", "count": int(len(self.model.faces))}, self.model.faces.astype(np.uint32)))
            await self._send_frame(client, loop, None)
            closed = False
            while not closed:
                raw = await queue.get()
                start, n, need_frame, ack = time.perf_counter(), 0, False, None
                while True:
                    if raw is None:
                        closed = True
                        break
                    frame, seq = await self._apply(client, raw, loop)
                    need_frame = need_frame or frame
                    if seq is not None:
                        ack = seq if ack is None else max(ack, seq)
                    n += 1
                    if queue.empty() or n >= MAX_BATCH or time.perf_counter() - start > BATCH_SECONDS:
                        break
                    raw = queue.get_nowait()
                if closed:
                    break
                self.coalesced += n - 1
                if need_frame:
                    await self._send_frame(client, loop, ack)
                elif ack is not None:
                    await ws.send(dumps({"type": "ack", "ack": ack}))
                await asyncio.sleep(0)  # let other pages' turns come
        except Exception as err:  # noqa: BLE001 - one broken connection must not stop the server
            if type(err).__name__.startswith("ConnectionClosed"):
                log.info("client %s disconnected", client.peer)
            else:
                log.exception("client %s: unexpected error; closing this connection", client.peer)
        finally:
            reading.cancel()
            client.cancel.set()
            if client.export is not None:
                client.export.cancel()
            del self._clients[cid]
            log.info("client %s closed", client.peer)

    async def _apply(self, client: _Client, raw, loop) -> tuple[bool, int | None]:
        """Apply one raw message; returns (whether the pose may have changed, its seq)."""
        msg = await self._decode(client, raw)
        if msg is None:
            return False, None
        seq, kind = msg.get("seq"), msg["type"]
        try:
            if kind == "hello":
                return True, seq
            if kind == "export":
                self._start_export(client, msg, seq, loop)
                return False, seq
            notices = client.session.apply(msg)
            for text in notices[:MAX_NOTICES]:
                client.warn(text)
                await client.ws.send(dumps({"type": "notice", "level": "warning", "message": text, "seq": seq}))
            if len(notices) > MAX_NOTICES:
                more = f"... and {len(notices) - MAX_NOTICES} more notices like these"
                await client.ws.send(dumps({"type": "notice", "level": "warning", "message": more, "seq": seq}))
            return kind not in ("camera", "fps"), seq
        except ProtocolError as err:
            await self._error(client, str(err), seq)
        except Exception as err:  # noqa: BLE001 - a bug handling one message must not drop the page
            if type(err).__name__.startswith("ConnectionClosed"):
                raise
            log.exception("client %s: error handling %s", client.peer, short(kind))
            await self._error(client, f"internal error handling {short(kind)}: {type(err).__name__}; the editor goes on", seq)
        return False, seq

    async def _decode(self, client: _Client, raw) -> dict | None:
        if isinstance(raw, (bytes, bytearray, memoryview)):
            await self._error(client, "binary messages are not understood: send JSON text", None)
            return None
        try:
            msg = json.loads(raw)
        except (ValueError, RecursionError) as err:
            await self._error(client, f"malformed message (not JSON): {short(str(err), 120)}", None)
            return None
        if not isinstance(msg, dict):
            await self._error(client, f"malformed message: expected a JSON object, got {type(msg).__name__}", None)
            return None
        try:
            check_seq(msg.get("seq"))
        except ProtocolError as err:
            await self._error(client, f"malformed message: {err}", None)
            return None
        if not isinstance(msg.get("type"), str):
            await self._error(client, "malformed message: no 'type'", msg.get("seq"))
            return None
        return msg

    async def _error(self, client: _Client, text: str, seq) -> None:
        client.warn(text)
        await client.ws.send(dumps({"type": "error", "message": text, "seq": seq}))

    def _solve(self, session: Session) -> tuple[Posed, np.ndarray]:
        """The frame to show and the pins shown with it (on the solver thread)."""
        m, s = self.model, session.state
        if session.view_time is not None:
            mask, values = session.pins_at(session.view_time)
            return m.solve_pinned(mask, values), mask
        if s.mode == "drive":
            return m.solve_driven(s.tau), s.pinned
        return m.solve_pinned(s.pinned, np.where(s.pinned, s.values, 0.0)), s.pinned

    async def _send_frame(self, client: _Client, loop, ack) -> None:
        session = client.session
        posed, shown_pins = await loop.run_in_executor(self._solver, self._solve, session)
        self.solve_times.append(posed.solve_s)
        del self.solve_times[:-10000]
        if not (np.all(np.isfinite(posed.theta)) and np.all(np.isfinite(posed.vertices)) and np.all(np.isfinite(posed.std))):
            await self._error(client, "the solver returned non-finite angles for this state; try undo", ack)
            return
        session.set_displayed(posed.theta)
        s = session.state
        header = {
            "type": "frame",
            "ack": ack,
            "mode": s.mode,
            "theta": posed.theta.tolist(),
            # per DOF, the std [rad] of its angle given the pins shown (0 where pinned): the
            # sliders' uncertainty bands (`jaxhand.render.gui.model.conditional_std`)
            "std": posed.std.tolist(),
            "values": s.values.tolist(),
            "pinned": s.pinned.tolist(),
            # While an animation frame is shown, the page marks the angles pinned in that frame.
            "shown_pinned": np.asarray(shown_pins).tolist(),
            "tau": s.tau.tolist(),
            "keys": [k.to_json() for k in s.keys],
            "duration": session.duration,
            "view_time": session.view_time,
            "can_undo": session.can_undo,
            "can_redo": session.can_redo,
            "fps": session.fps,
            "num_vertices": int(len(posed.vertices)),
            "solve_ms": 1e3 * posed.solve_s,
            "camera": session.camera,
        }
        await client.ws.send(pack(header, posed.vertices, posed.normals, posed.keypoints))

    # ------------------------------------------------------------------ exports

    def _start_export(self, client: _Client, msg: dict, seq, loop) -> None:
        if client.export is not None and not client.export.done():
            raise ProtocolError("an export is already running for this page: wait for it to finish (one at a time)")
        job = export_job(msg, client.session, self.default_camera)
        client.export = self._exporter.submit(job, client.cancel)
        task = asyncio.ensure_future(self._finish_export(client, client.export, job.format, seq))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _finish_export(self, client: _Client, future, fmt: str, seq) -> None:
        start = time.perf_counter()
        try:
            fields = await asyncio.wrap_future(future)
        except (ExportCancelled, concurrent.futures.CancelledError, asyncio.CancelledError):
            return
        except Exception as err:  # noqa: BLE001 - reported to the page, the server goes on
            log.exception("export %s failed", fmt)
            try:
                await self._error(client, f"export {fmt} failed: {type(err).__name__}: {short(str(err), 200)}", seq)
            except Exception:  # noqa: BLE001 - the page has gone
                pass
            return
        log.info("export %s: %d bytes in %.2f s", fmt, fields["bytes"], time.perf_counter() - start)
        try:
            await client.ws.send(dumps({"type": "export", **fields, "seq": seq}))
        except Exception:  # noqa: BLE001 - the page has gone; the file stays until evicted
            pass


# ---------------------------------------------------------------------------- running it


@functools.cache
def _rest_response() -> type:
    from websockets.http11 import Response

    class Rest(Response):
        """The end of a response whose status line, headers and first bytes were written to the
        connection already: it serializes to its body alone."""

        def serialize(self) -> bytes:
            return bytes(self.body)

    return Rest


class ServerThread:
    """An `EditorServer` running on its own event loop in a background thread (tests, notebooks).

    ``with ServerThread(model, port=0) as srv: ... srv.url ...`` (keyword arguments go to
    `EditorServer`).
    """

    def __init__(self, model: EditorModel | None = None, host: str = "127.0.0.1", port: int = 0, **kwargs):
        self.server = EditorServer(model, host, port, **kwargs)
        self._loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, name="jaxhand-gui-server", daemon=True)
        self._error: BaseException | None = None
        self._thread.start()
        self._ready.wait(60)
        if self._error is not None:
            raise self._error

    def _run(self):
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self.server.start())
        except BaseException as err:  # noqa: BLE001 - re-raised in the caller's thread
            self._error = err
            self._ready.set()
            return
        self._ready.set()
        self._loop.run_forever()

    @property
    def url(self) -> str:
        """The page's URL with its token."""
        return self.server.url

    @property
    def origin(self) -> str:
        """``http://127.0.0.1:PORT``: prefix of every other HTTP path (assets, downloads)."""
        return self.server.origin

    @property
    def ws_url(self) -> str:
        return self.server.ws_url

    def close(self):
        if self._loop.is_running():
            asyncio.run_coroutine_threadsafe(self.server.close(), self._loop).result(30)
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(30)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def check_listen_address(host: str, port: int) -> None:
    """Fail fast, before compiling anything, when `host` does not resolve or `port` is taken.

    **Raises:** `OSError` with a one-line message naming the host or port.
    """
    try:
        infos = socket.getaddrinfo(host or None, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except (socket.gaierror, UnicodeError) as err:  # UnicodeError: a name IDNA cannot encode (an empty or long label)
        reason = getattr(err, "strerror", None) or err
        raise OSError(f"cannot listen on --host {host!r}: not a known address of this machine ({reason})") from None
    if port == 0:
        return
    for family, kind, proto, _, address in infos[:1]:
        with socket.socket(family, kind, proto) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind(address)
            except OSError as err:
                raise OSError(
                    f"cannot listen on {host}:{port}: {err.strerror}; pick another --port (0 = any free port)"
                ) from None


def serve(
    host: str = "127.0.0.1",
    port: int = DEFAULT_PORT,
    open_browser: bool = False,
    hand=None,
    *,
    allowed_hosts: tuple[str, ...] = (),
) -> None:
    """Run the pose editor until interrupted (Ctrl-C).

    **Arguments:**

    - `host`: interface to listen on (default loopback only; any other prints a warning).
    - `port`: TCP port (0 picks a free one).
    - `open_browser`: open the page in the default browser once the server is up.
    - `hand`: a `jaxhand.hand.Hand` (default: `default_hand()`).
    - `allowed_hosts`: more Host names the page may be opened under.

    **Raises:** `OSError` (before compiling) when `host` or `port` cannot be used.
    """
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(levelname)s: %(message)s")
        log.setLevel(logging.INFO)
    warning = exposure_warning(host)
    if warning:
        print(f"jaxhand gui: {warning}", file=sys.stderr, flush=True)
    check_listen_address(host, port)
    print("jaxhand gui: compiling the solver ...", flush=True)
    model = EditorModel(hand)

    async def run():
        server = await EditorServer(model, host, port, allowed_hosts=allowed_hosts).start()
        print(f"jaxhand gui: serving the pose editor at {server.url}  (Ctrl-C to stop)", flush=True)
        if is_wildcard(host):
            print(f"jaxhand gui: from other machines: http://{socket.gethostname()}:{server.port}/?token={server.token}", flush=True)
        if open_browser:
            import webbrowser

            webbrowser.open(server.url)
        try:
            await asyncio.Future()
        finally:
            await server.close()

    try:
        asyncio.run(run())
    except KeyboardInterrupt:
        print("jaxhand gui: stopped", flush=True)


def main(argv: list[str] | None = None) -> int:
    """Command line: ``jaxhand gui [--host H] [--port P] [--open] [--allow-host NAME]``."""
    p = argparse.ArgumentParser(prog="jaxhand gui", description="Interactive pose editor in the browser.")
    p.add_argument("--host", default="127.0.0.1", help="interface to listen on (default 127.0.0.1, this machine only)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"TCP port (default {DEFAULT_PORT}; 0 = any free port)")
    p.add_argument("--open", action="store_true", help="open the page in the default browser")
    p.add_argument(
        "--allow-host", action="append", default=[], metavar="NAME",
        help="also accept the page under this host name (e.g. this machine's DNS name with --host 0.0.0.0)",
    )
    args = p.parse_args(argv)
    if not 0 <= args.port <= 65535:
        p.error(f"--port must be in [0, 65535], got {args.port}")
    try:
        serve(args.host, args.port, args.open, allowed_hosts=tuple(args.allow_host))
    except OSError as err:
        print(f"jaxhand gui: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
