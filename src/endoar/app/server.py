"""The browser UI's web server: FastAPI app over a `LiveSession`.

Endpoints (JSON unless said otherwise):

- ``GET /``: the page (static/index.html); ``/static/*``: its script and style sheet.
- ``GET /api/state``: annotations, tracking status, pose age, latency, fps, warnings, layers, limits; what the
  chain runs on (``depth_source`` e.g. "fused", ``pose_source`` "em" on the twin, "igtl" / "ndi" / "replay" /
  "em-sim" on devices, ``depth_label``, ``pose_label``, ``chain``, ``calibration``; latencies and pose ages
  labelled, ``latency_label`` "modelled" on the twin, "measured" on devices), ``sources`` (on devices: each
  source's status, items and error; null on the twin) and the twin's truth (``truth_available``;
  ``annotation_error_mm`` per annotation, ``annotation_error_max_mm``, ``truth_projected``, ``pose_error_mm``,
  ``true_tip_world_mm``: empty or null on devices, never made up) - `LiveSession.state`.
- ``GET /api/annotations``: every annotation in full (with its drag samples and source pose).
- ``POST /api/annotations``: ``{"u": .., "v": .., "frame": n?, "label": ""?}`` places a point,
  ``{"points": [[u, v], ...], "frames": [n, ...]?}`` a polyline (raw image pixels); 400 where the
  pixel has no depth, 422 for malformed bodies or more drag samples than allowed, 409 when the session
  holds the most annotations / points it keeps.
- ``DELETE /api/annotations/{id}``: 404 when unknown.
- ``POST /api/layers``: ``{"annotations": bool, "structures": bool, "path": bool, "hud": bool, "truth": bool}``
  (any subset; "truth": the twin's ground truth of each annotation drawn beside endoar's, off by default).
- ``POST /api/pause`` ``{"paused": bool}``.
- ``GET /api/triplanar/{axial|coronal|sagittal}.png``: slices through the tip (cached ~1 s); 404 without a
  volume (devices without a plan).
- ``GET /api/frame.jpg``: the latest augmented frame (its own MIME type).
- ``WS /ws``: the server pushes ``{"type": "frame", "frame": n, "mime": .., "data": base64, "state": {...}}``,
  latest frame only: a slow client skips frames, nothing queues.

Access (docs/security.md, "Browser UI"), checked by `GuardMiddleware` on every HTTP request and WebSocket,
the static files and the OpenAPI schema included, in this order:

1. Host: the ``Host`` header must name the served address (`AccessPolicy`): on a loopback bind
   ``localhost``, ``127.0.0.1`` or ``::1``; otherwise the bound address, this machine's name, any IP literal
   on a wildcard bind, and names given with `allowed_hosts`. A DNS-rebound name is refused (403).
2. Origin: a request that carries ``Origin`` (every browser WebSocket, every cross-origin or POST request)
   must come from the page's own origin, scheme, host and port, and not be a cross-site browser sub-request
   (``Sec-Fetch-Site: cross-site``); otherwise 403.
3. Token: bound to a loopback address, no token is needed (unless one is given). Bound to any other
   interface a token is required: ``?token=T`` (query), ``Authorization: Bearer T`` or ``X-Endoar-Token: T``
   (header); 401 otherwise. The page passes it on to its script, its requests and its WebSocket.
4. Size: a request body over `max_body_bytes` (64 KiB) is refused with 413 before it is read in full.

A refused WebSocket is accepted and closed at once with code 1008 (policy violation) and the reason; no
frame is sent. Over `max_websockets` viewers, a new one is closed with 1013 (try again later).
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import ipaddress
import json
import logging
import secrets
import socket
import time
from pathlib import Path
from typing import Iterable, Optional
from urllib.parse import quote, urlsplit

from fastapi import FastAPI, HTTPException, Request, WebSocket, WebSocketDisconnect
from fastapi.responses import HTMLResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict, Field, model_validator
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import Headers, QueryParams

from endoar.app.session import (MAX_DRAG_SAMPLES, MAX_LABEL_CHARS, UI_LAYERS, LimitError, LiveSession,
                                StoreFullError)
from endoar.errors import DataError, EndoarError

__all__ = ["AccessPolicy", "GuardMiddleware", "TokenAuth", "is_loopback", "create_app", "new_token",
           "MAX_BODY_BYTES", "MAX_WEBSOCKETS"]

logger = logging.getLogger(__name__)

STATIC = Path(__file__).parent / "static"
TRIPLANAR = ("axial", "coronal", "sagittal")

#: Largest request body, bytes: a polyline of MAX_DRAG_SAMPLES samples with their frames is about 20 KB of JSON.
MAX_BODY_BYTES = 64 * 1024
#: Most WebSocket viewers at once (each costs one frame message per frame).
MAX_WEBSOCKETS = 8
#: Headers of every HTTP response: no framing by other sites (click-jacking), no MIME sniffing, no token in a
#: Referer, and the page loads and talks to nothing but this server.
SECURITY_HEADERS = (
    (b"x-content-type-options", b"nosniff"),
    (b"x-frame-options", b"DENY"),
    (b"referrer-policy", b"no-referrer"),
    (b"content-security-policy", b"default-src 'self'; img-src 'self' data:; connect-src 'self'; "
                                 b"frame-ancestors 'none'; base-uri 'none'; form-action 'none'"),
)
_WILDCARD = ("0.0.0.0", "::", "")


def is_loopback(host: str) -> bool:
    """True for 127.0.0.0/8, ::1 and 'localhost'."""
    if host.strip().lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def new_token() -> str:
    return secrets.token_urlsafe(18)


class TokenAuth:
    """Access-token check for HTTP requests and WebSockets.

    Args:
        host: the address the server binds to.
        token: the token; None on a loopback host means no check. A non-loopback host without a
            token is refused (ValueError): `endoar serve` generates one.
    """

    def __init__(self, host: str, token: str | None = None) -> None:
        self.host = host
        self.token = token or None
        if not is_loopback(host) and not self.token:
            raise ValueError(f"token: required when binding to the non-loopback host {host!r}")

    @property
    def required(self) -> bool:
        return self.token is not None

    def check(self, headers, query) -> bool:
        """True when the request may pass (`headers`, `query`: mappings)."""
        if not self.required:
            return True
        given = query.get("token") or headers.get("x-endoar-token") or ""
        auth = headers.get("authorization") or ""
        if not given and auth.lower().startswith("bearer "):
            given = auth[7:].strip()
        return bool(given) and hmac.compare_digest(given.encode(), self.token.encode())

    def __call__(self, request: Request) -> None:
        """FastAPI dependency: 401 without a valid token."""
        if not self.check(request.headers, request.query_params):
            raise HTTPException(status_code=401, detail=TOKEN_REQUIRED)


TOKEN_REQUIRED = "access token required (?token=..., Authorization: Bearer ... or X-Endoar-Token: ...)"


def _split_host(value: str) -> tuple[str, int | None] | None:
    """(host name lower-cased without brackets, port or None) of a Host header value; None if malformed."""
    value = value.strip()
    if not value or any(c in value for c in "/@?#\\ "):
        return None
    try:
        parts = urlsplit("//" + value)
        name, port = parts.hostname, parts.port
    except ValueError:
        return None
    if not name:
        return None
    return name.rstrip("."), port


def _is_ip(name: str) -> bool:
    try:
        ipaddress.ip_address(name)
        return True
    except ValueError:
        return False


class AccessPolicy:
    """Who may talk to the server: Host, Origin and token checks (module docstring).

    Args:
        host: the address the server binds to.
        token: access token (`TokenAuth`).
        allowed_hosts: further host names (or IPs) the UI is reached by, e.g. a DNS name of this machine.
    """

    def __init__(self, host: str, token: str | None = None, allowed_hosts: Iterable[str] = ()) -> None:
        self.auth = TokenAuth(host, token)
        bind = host.strip().strip("[]").lower()
        names = {str(h).strip().strip("[]").lower().rstrip(".") for h in allowed_hosts if str(h).strip()}
        if is_loopback(host):
            names |= {"localhost", "127.0.0.1", "::1", bind}
            self.any_ip = False
        else:
            with contextlib.suppress(OSError):
                names.add(socket.gethostname().lower())  # no DNS look-up: add FQDNs with allowed_hosts
            self.any_ip = bind in _WILDCARD  # any interface: a browser that typed an IP address reached us by it
            if not self.any_ip:
                names.add(bind)
            else:
                names.add("localhost")
        self.names = frozenset(n for n in names if n)

    def host_allowed(self, name: str) -> bool:
        """True when host `name` (no port) is one this server is served at."""
        name = name.lower().rstrip(".")
        return name in self.names or (self.any_ip and _is_ip(name))

    def refusal(self, scheme: str, headers: Headers, query: QueryParams) -> tuple[int, str] | None:
        """(HTTP status, reason) when the request must be refused, None when it may pass."""
        raw_host = headers.get("host")
        host = _split_host(raw_host) if raw_host is not None else None
        if host is None or not self.host_allowed(host[0]):
            return 403, f"Host: {raw_host!r} is not an address this server is served at"
        origin = headers.get("origin")
        if origin is not None:
            secure = scheme in ("https", "wss")
            default = 443 if secure else 80
            parts = _split_host(origin.split("://", 1)[1]) if "://" in origin else None
            o_scheme = origin.split("://", 1)[0].lower() if "://" in origin else ""
            same = (parts is not None and o_scheme == ("https" if secure else "http")
                    and parts[0] == host[0] and (parts[1] or default) == (host[1] or default))
            if not same:
                return 403, f"Origin: {origin[:80]!r} is not this server's page (cross-site request refused)"
        if headers.get("sec-fetch-site", "").lower() == "cross-site" and \
                headers.get("sec-fetch-mode", "").lower() != "navigate":
            return 403, "Sec-Fetch-Site: cross-site sub-request refused"
        if not self.auth.check(headers, query):
            return 401, TOKEN_REQUIRED
        return None


class GuardMiddleware:
    """ASGI middleware: `AccessPolicy` on every HTTP request and WebSocket, the body size bound, and the
    security headers (module docstring).

    Args:
        app: the ASGI app.
        policy: the AccessPolicy.
        max_body_bytes: largest request body, bytes (413 beyond).
    """

    def __init__(self, app, policy: AccessPolicy, max_body_bytes: int = MAX_BODY_BYTES) -> None:
        if int(max_body_bytes) != max_body_bytes or max_body_bytes < 1:
            raise ValueError(f"max_body_bytes: expected an integer >= 1, got {max_body_bytes!r}")
        self.app = app
        self.policy = policy
        self.max_body_bytes = int(max_body_bytes)
        self.refused = 0  # requests refused by the policy (Host, Origin, token), for tests and the log
        self._logged_at = -1e9

    def _note_refusal(self, kind: str, reason: str) -> None:
        """Count a refusal; log it at most every 10 s (a hostile page must not flood the log)."""
        self.refused += 1
        now = time.monotonic()
        if now - self._logged_at >= 10.0:
            self._logged_at = now
            logger.warning("refused a %s request (%d so far): %s", kind, self.refused, reason)

    async def __call__(self, scope, receive, send) -> None:
        kind = scope["type"]
        if kind not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        headers = Headers(scope=scope)
        refused = self.policy.refusal(scope.get("scheme", "http"), headers, QueryParams(scope.get("query_string", b"")))
        if refused is not None:
            self._note_refusal(kind, refused[1])
        if kind == "websocket":
            if refused is not None:
                await _close_websocket(receive, send, 1008, refused[1])
                return
            await self.app(scope, receive, send)
            return

        async def send_secured(message) -> None:
            if message["type"] == "http.response.start":
                have = {k.lower() for k, _ in message.get("headers", [])}
                message = {**message, "headers": [*message.get("headers", []),
                                                  *((k, v) for k, v in SECURITY_HEADERS if k not in have)]}
            await send(message)

        if refused is not None:
            await JSONResponse({"detail": refused[1]}, status_code=refused[0])(scope, receive, send_secured)
            return
        declared = headers.get("content-length")
        if declared is not None:
            if not declared.strip().isdigit():
                await JSONResponse({"detail": f"Content-Length: expected a byte count, got {declared[:40]!r}"},
                                   status_code=400)(scope, receive, send_secured)
                return
            if int(declared) > self.max_body_bytes:
                await self._too_large(int(declared), scope, receive, send_secured)
                return
        # read the body (bounded) before the app sees it: a chunked body without a length is cut off too
        body, more = bytearray(), True
        while more:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            body += message.get("body", b"")
            more = message.get("more_body", False)
            if len(body) > self.max_body_bytes:
                await self._too_large(len(body), scope, receive, send_secured, at_least=True)
                return
        replayed = False

        async def replay():
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": bytes(body), "more_body": False}
            return await receive()  # after the body: the disconnect, when it comes

        await self.app(scope, replay, send_secured)

    async def _too_large(self, size: int, scope, receive, send, at_least: bool = False) -> None:
        got = f"{'more than ' if at_least else ''}{size}"
        await JSONResponse({"detail": f"request body: at most {self.max_body_bytes} bytes, got {got}"},
                           status_code=413, headers={"Connection": "close"})(scope, receive, send)


async def _close_websocket(receive, send, code: int, reason: str) -> None:
    """Accept a WebSocket and close it at once with `code` and `reason` (so the client sees the code)."""
    message = await receive()
    if message["type"] != "websocket.connect":
        return
    await send({"type": "websocket.accept"})
    await send({"type": "websocket.close", "code": code, "reason": reason.encode()[:120].decode("utf-8", "ignore")})


class PointBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    u: Optional[float] = None
    v: Optional[float] = None
    points: Optional[list[tuple[float, float]]] = Field(None, max_length=MAX_DRAG_SAMPLES)
    frame: Optional[int] = None
    frames: Optional[list[int]] = Field(None, max_length=MAX_DRAG_SAMPLES)
    label: str = Field("", max_length=MAX_LABEL_CHARS)

    @model_validator(mode="after")
    def _one_kind(self):
        point = self.u is not None or self.v is not None
        if point and (self.u is None or self.v is None):
            raise ValueError("a point needs both u and v")
        if point == (self.points is not None):
            raise ValueError("give either u and v (a point) or points (a polyline)")
        if self.points is not None and len(self.points) < 2:
            raise ValueError(f"points: a polyline needs at least 2 points, got {len(self.points)}")
        return self


class LayersBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    annotations: Optional[bool] = None
    structures: Optional[bool] = None
    path: Optional[bool] = None
    hud: Optional[bool] = None
    truth: Optional[bool] = None


class PauseBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    paused: bool


def _index_html(token: str | None) -> str:
    """The page, its script and style sheet URLs carrying the token when one is required."""
    html = (STATIC / "index.html").read_text(encoding="utf-8")
    if token:
        t = quote(token, safe="")
        for name in ("app.js", "app.css"):
            html = html.replace(f'"/static/{name}"', f'"/static/{name}?token={t}"')
    return html


def _frame_message(session: LiveSession, f) -> str:
    """The WebSocket message of frame `f`, as JSON text (built in a worker thread, not on the event loop)."""
    return json.dumps({"type": "frame", "frame": f.index, "mime": f.mime, "data": f.b64(), "state": session.state(f)})


def create_app(session: LiveSession, *, host: str = "127.0.0.1", token: str | None = None,
               start_loop: bool = True, ws_period_s: float = 0.02, allowed_hosts: Iterable[str] = (),
               max_body_bytes: int = MAX_BODY_BYTES, max_websockets: int = MAX_WEBSOCKETS) -> FastAPI:
    """The FastAPI app over a session.

    Args:
        session: the LiveSession (its loop is started on app start-up when `start_loop`, stopped on shut-down).
        host: the bind address (decides whether a token is required, `TokenAuth`, and which Host headers pass,
            `AccessPolicy`).
        token: access token (required for non-loopback hosts).
        start_loop: run the session's background render loop with the app.
        ws_period_s: how often a WebSocket looks for a newer frame, s.
        allowed_hosts: further host names the UI is reached by (`AccessPolicy`).
        max_body_bytes: largest request body, bytes (413 beyond).
        max_websockets: most WebSocket viewers at once (1013 beyond).
    """
    policy = AccessPolicy(host, token, allowed_hosts)
    auth = policy.auth
    if int(max_websockets) != max_websockets or max_websockets < 1:
        raise ValueError(f"max_websockets: expected an integer >= 1, got {max_websockets!r}")
    index_html = _index_html(auth.token if auth.required else None)
    viewers = {"n": 0}

    @contextlib.asynccontextmanager
    async def lifespan(_app):
        if start_loop:
            session.start()
        try:
            yield
        finally:
            if start_loop:
                await asyncio.get_running_loop().run_in_executor(None, session.stop)

    app = FastAPI(title="endoar live AR", docs_url=None, redoc_url=None, lifespan=lifespan)
    app.state.session = session
    app.state.auth = auth
    app.state.policy = policy
    app.add_middleware(GuardMiddleware, policy=policy, max_body_bytes=max_body_bytes)

    app.mount("/static", StaticFiles(directory=STATIC), name="static")

    @app.get("/")
    def index():
        return HTMLResponse(index_html, headers={"Cache-Control": "no-store"})

    @app.get("/api/state")
    def state():
        return session.state()

    @app.get("/api/annotations")
    def annotations():
        return session.store.to_dict()

    @app.post("/api/annotations")
    def add_annotation(body: PointBody):
        try:
            if body.points is not None:
                ann = session.drag(body.points, body.frames, label=body.label)
            else:
                ann = session.click(body.u, body.v, frame=body.frame, label=body.label)
        except StoreFullError as exc:
            raise HTTPException(status_code=409, detail=str(exc)) from None
        except LimitError as exc:
            raise HTTPException(status_code=422, detail=str(exc)) from None
        except (DataError, ValueError) as exc:  # no depth there, pixel outside the image, stale pose
            raise HTTPException(status_code=400, detail=str(exc)) from None
        except EndoarError as exc:
            raise HTTPException(status_code=400, detail=str(exc)) from None
        return {"annotation": ann.to_dict(), "count": len(session.store)}

    @app.delete("/api/annotations/{annotation_id}")
    def delete_annotation(annotation_id: str):
        if not session.remove(annotation_id):
            raise HTTPException(status_code=404, detail=f"annotation {annotation_id[:40]!r} not found")
        return {"removed": annotation_id, "count": len(session.store)}

    @app.post("/api/layers")
    def layers(body: LayersBody):
        toggles = {k: v for k, v in body.model_dump().items() if v is not None and k in UI_LAYERS}
        return {"layers": session.set_layers(**toggles)}

    @app.post("/api/pause")
    def pause(body: PauseBody):
        session.set_paused(body.paused)
        return {"paused": session.paused}

    @app.get("/api/triplanar/{view}.png")
    def triplanar(view: str):
        if view not in TRIPLANAR:
            raise HTTPException(status_code=404, detail=f"view: expected one of {list(TRIPLANAR)}, got {view[:40]!r}")
        try:
            pngs = session.triplanar_png()
        except DataError as exc:  # a session on devices without a plan: no volume
            raise HTTPException(status_code=404, detail=str(exc)) from None
        return Response(pngs[view], media_type="image/png", headers={"Cache-Control": "no-store"})

    @app.get("/api/frame.jpg")
    def frame():
        f = session.latest()
        if f is None:
            return JSONResponse({"detail": "no frame yet"}, status_code=503)
        return Response(f.encoded, media_type=f.mime, headers={"Cache-Control": "no-store"})

    @app.websocket("/ws")
    async def ws(websocket: WebSocket):
        # Host, Origin and token were checked by GuardMiddleware (1008 there); this checks the token again so
        # that the endpoint stays closed if the app is mounted without the middleware
        if not auth.check(websocket.headers, websocket.query_params):
            await websocket.accept()
            await websocket.close(code=1008, reason="access token required")
            return
        if viewers["n"] >= max_websockets:
            await websocket.accept()
            await websocket.close(code=1013, reason=f"at most {max_websockets} viewers; try again later")
            return
        viewers["n"] += 1
        closed = asyncio.Event()

        async def read_until_closed():  # the client sends nothing we use; its messages are read and dropped
            try:
                while (await websocket.receive())["type"] != "websocket.disconnect":
                    pass
            except (WebSocketDisconnect, RuntimeError, OSError):
                pass
            finally:
                closed.set()

        reader = None
        try:
            await websocket.accept()
            reader = asyncio.create_task(read_until_closed())
            last = -1
            while not closed.is_set():
                f = session.latest()
                if f is None or f.index == last:
                    with contextlib.suppress(TimeoutError):
                        await asyncio.wait_for(closed.wait(), ws_period_s)
                    continue
                if last >= 0 and f.index > last + 1:
                    session.dropped += f.index - last - 1
                last = f.index
                text = await run_in_threadpool(_frame_message, session, f)
                await websocket.send_text(text)  # awaits the socket: while it is slow, newer frames replace older
        except (WebSocketDisconnect, RuntimeError, OSError):  # OSError: uvicorn's ClientDisconnected
            logger.debug("websocket closed")
        finally:
            viewers["n"] -= 1
            if reader is not None:
                reader.cancel()

    return app
