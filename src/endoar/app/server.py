"""The browser UI's web server: FastAPI app over a `LiveSession`.

Endpoints (JSON unless said otherwise):

- ``GET /``: the page (static/index.html); ``/static/*``: its script and style sheet.
- ``GET /api/state``: annotations, tracking status, pose age, latency, fps, warnings, layers.
- ``POST /api/annotations``: ``{"u": .., "v": .., "frame": n?, "label": ""?}`` places a point,
  ``{"points": [[u, v], ...], "frames": [n, ...]?}`` a polyline (raw image pixels); 400 where the
  pixel has no depth, 422 for malformed bodies.
- ``DELETE /api/annotations/{id}``: 404 when unknown.
- ``POST /api/layers``: ``{"annotations": bool, "structures": bool, "path": bool, "hud": bool}`` (any subset).
- ``POST /api/pause`` ``{"paused": bool}``.
- ``GET /api/triplanar/{axial|coronal|sagittal}.png``: slices through the tip (cached ~1 s).
- ``GET /api/frame.jpg``: the latest augmented frame (its own MIME type).
- ``WS /ws``: the server pushes ``{"type": "frame", "frame": n, "mime": .., "data": base64, "state": {...}}``,
  latest frame only: a slow client skips frames, nothing queues.

Access: bound to a loopback address, no token is needed (unless one is given). Bound to any other
interface a token is required: ``?token=T`` (query), ``Authorization: Bearer T`` or ``X-Endoar-Token: T``
(header), on HTTP (401 otherwise) and on the WebSocket (closed with code 1008 before accepting).
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import ipaddress
import logging
import secrets
from pathlib import Path
from typing import Optional

from fastapi import Depends, FastAPI, HTTPException, Request, WebSocket, WebSocketDisconnect
from fastapi.responses import FileResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict, Field, model_validator

from endoar.app.session import UI_LAYERS, LiveSession
from endoar.errors import DataError, EndoarError

__all__ = ["TokenAuth", "is_loopback", "create_app", "new_token"]

logger = logging.getLogger(__name__)

STATIC = Path(__file__).parent / "static"
TRIPLANAR = ("axial", "coronal", "sagittal")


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
            raise HTTPException(status_code=401, detail="access token required (?token=... or Authorization: Bearer ...)")


class PointBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    u: Optional[float] = None
    v: Optional[float] = None
    points: Optional[list[tuple[float, float]]] = None
    frame: Optional[int] = None
    frames: Optional[list[int]] = None
    label: str = Field("", max_length=200)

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


class PauseBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    paused: bool


def create_app(session: LiveSession, *, host: str = "127.0.0.1", token: str | None = None,
               start_loop: bool = True, ws_period_s: float = 0.02) -> FastAPI:
    """The FastAPI app over a session.

    Args:
        session: the LiveSession (its loop is started on app start-up when `start_loop`, stopped on shut-down).
        host: the bind address (decides whether a token is required, `TokenAuth`).
        token: access token (required for non-loopback hosts).
        start_loop: run the session's background render loop with the app.
        ws_period_s: how often a WebSocket looks for a newer frame, s.
    """
    auth = TokenAuth(host, token)
    guard = [Depends(auth)]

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

    app.mount("/static", StaticFiles(directory=STATIC), name="static")

    @app.get("/", dependencies=guard)
    def index():
        return FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-store"})

    @app.get("/api/state", dependencies=guard)
    def state():
        return session.state()

    @app.post("/api/annotations", dependencies=guard)
    def add_annotation(body: PointBody):
        try:
            if body.points is not None:
                ann = session.drag(body.points, body.frames)
            else:
                ann = session.click(body.u, body.v, frame=body.frame, label=body.label)
        except (DataError, ValueError) as exc:  # no depth there, pixel outside the image, stale pose
            raise HTTPException(status_code=400, detail=str(exc)) from None
        except EndoarError as exc:
            raise HTTPException(status_code=400, detail=str(exc)) from None
        return {"annotation": ann.to_dict(), "count": len(session.store)}

    @app.delete("/api/annotations/{annotation_id}", dependencies=guard)
    def delete_annotation(annotation_id: str):
        if not session.remove(annotation_id):
            raise HTTPException(status_code=404, detail=f"annotation {annotation_id!r} not found")
        return {"removed": annotation_id, "count": len(session.store)}

    @app.post("/api/layers", dependencies=guard)
    def layers(body: LayersBody):
        toggles = {k: v for k, v in body.model_dump().items() if v is not None and k in UI_LAYERS}
        return {"layers": session.set_layers(**toggles)}

    @app.post("/api/pause", dependencies=guard)
    def pause(body: PauseBody):
        session.set_paused(body.paused)
        return {"paused": session.paused}

    @app.get("/api/triplanar/{view}.png", dependencies=guard)
    def triplanar(view: str):
        if view not in TRIPLANAR:
            raise HTTPException(status_code=404, detail=f"view: expected one of {list(TRIPLANAR)}, got {view!r}")
        return Response(session.triplanar_png()[view], media_type="image/png", headers={"Cache-Control": "no-store"})

    @app.get("/api/frame.jpg", dependencies=guard)
    def frame():
        f = session.latest()
        if f is None:
            return JSONResponse({"detail": "no frame yet"}, status_code=503)
        return Response(f.encoded, media_type=f.mime, headers={"Cache-Control": "no-store"})

    @app.websocket("/ws")
    async def ws(websocket: WebSocket):
        if not auth.check(websocket.headers, websocket.query_params):
            await websocket.close(code=1008)
            return
        await websocket.accept()
        last = -1
        try:
            while True:
                f = session.latest()
                if f is None or f.index == last:
                    await asyncio.sleep(ws_period_s)
                    continue
                if last >= 0 and f.index > last + 1:
                    session.dropped += f.index - last - 1
                last = f.index
                msg = {"type": "frame", "frame": f.index, "mime": f.mime, "data": f.b64(), "state": session.state(f)}
                await websocket.send_json(msg)  # awaits the socket: while it is slow, newer frames replace older
        except (WebSocketDisconnect, RuntimeError, ConnectionError):
            logger.debug("websocket closed")

    return app
