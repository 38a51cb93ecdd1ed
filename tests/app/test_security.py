"""Reliability and security of the browser UI (issue 11, classes 3, 4 and the busy-port case of 9).

Every input is crafted here. Class 3: a request cannot freeze the UI (bounded body, drag samples, polyline points,
annotation count and total points; the state stays small; requests never render in their own thread; the first
SIGTERM shuts `endoar serve` down). Class 4: another web page can neither read nor drive the UI (Host and Origin
checked on HTTP and WebSocket; off loopback the token guards everything, static files and schema included; a
refused WebSocket is closed with 1008). Class 9: `serve` on a busy port is one line and exit 2.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import threading
import time

import numpy as np
import pytest

pytest.importorskip("fastapi")
pytest.importorskip("httpx2", reason="starlette's TestClient needs httpx2")

from fastapi.testclient import TestClient  # noqa: E402
from starlette.websockets import WebSocketDisconnect  # noqa: E402

from endoar.app.server import MAX_BODY_BYTES, AccessPolicy, create_app  # noqa: E402
from endoar.app.session import (MAX_ANNOTATIONS, MAX_DRAG_SAMPLES, MAX_POLYLINE_POINTS,  # noqa: E402
                                MAX_TOTAL_POINTS, LimitError, StoreFullError)

BASE = "http://127.0.0.1:8765"  # as tests/app/conftest.py: the Host the server checks
WS = "ws://127.0.0.1:8765/ws"


def _valid(session):
    f = session.latest()
    vs, us = np.nonzero(np.isfinite(f.depth_mm))
    return f, us, vs


def _zigzag(session, n):
    """n drag samples jumping between far-apart pixels with depth: a 3D curve metres long."""
    f, us, vs = _valid(session)
    order = np.argsort(f.depth_mm[vs, us])
    near, far = order[: max(1, len(order) // 10)], order[-max(1, len(order) // 10):]
    idx = [near[i % len(near)] if i % 2 else far[i % len(far)] for i in range(n)]
    return [[float(us[i]), float(vs[i])] for i in idx], f.index


def _ws_close_code(client, url=WS, headers=None) -> int:
    with pytest.raises(WebSocketDisconnect) as exc:
        with client.websocket_connect(url, headers=headers or {}) as ws:
            ws.receive_json()
    return exc.value.code


# ---------------------------------------------------------------------- class 3: bounded work per request
def test_exception_huge_polyline_body_refused_fast(client, session):
    pts = [[float(i % 96), float((i * 7) % 96)] for i in range(20_000)]  # the 200 KB request
    body = json.dumps({"points": pts}).encode()
    assert len(body) > 3 * MAX_BODY_BYTES
    t0 = time.monotonic()
    r = client.post("/api/annotations", content=body, headers={"Content-Type": "application/json"})
    assert time.monotonic() - t0 < 5.0
    assert r.status_code == 413
    assert f"at most {MAX_BODY_BYTES} bytes" in r.json()["detail"]
    # the same body without a Content-Length (chunked): cut off once the bound is passed
    r = client.post("/api/annotations", content=(body[i:i + 8192] for i in range(0, len(body), 8192)),
                    headers={"Content-Type": "application/json"})
    assert r.status_code == 413
    assert len(session.store) == 0


def test_exception_too_many_drag_samples(client, session):
    pts, _ = _zigzag(session, MAX_DRAG_SAMPLES + 1)
    body = json.dumps({"points": pts}).encode()
    assert len(body) < MAX_BODY_BYTES  # small enough to pass the byte bound: the sample bound refuses it
    r = client.post("/api/annotations", content=body, headers={"Content-Type": "application/json"})
    assert r.status_code == 422 and str(MAX_DRAG_SAMPLES) in r.text
    with pytest.raises(LimitError, match="drag samples"):
        session.drag(pts)
    assert len(session.store) == 0


def test_exception_deep_json_and_bad_length(client, session):
    r = client.post("/api/annotations", content=b"[" * 60_000, headers={"Content-Type": "application/json"})
    assert r.status_code in (400, 422)
    r = client.post("/api/annotations", content=b"{}", headers={"Content-Type": "application/json",
                                                                "Content-Length": "-1"})
    assert r.status_code == 400
    assert len(session.store) == 0


def test_feature_polyline_resampled_and_capped(client, session):
    pts, frame = _zigzag(session, 300)
    r = client.post("/api/annotations", json={"points": pts, "frames": [frame] * len(pts)})
    assert r.status_code == 200, r.text
    a = np.asarray(r.json()["annotation"]["points_world"])
    assert len(a) == MAX_POLYLINE_POINTS  # metres of zigzag: capped, spacing made coarser
    gaps = np.linalg.norm(np.diff(a, axis=0), axis=1)
    assert gaps.max() > 2.0  # coarser than 1 mm ...
    # ... and uniform along the arc: the chord of any step is at most the arc step (last one may be shorter)
    f, us, vs = _valid(session)
    session.store.clear()
    row = int(np.median(vs))
    cols = np.sort(us[vs == row])[:12]
    r = client.post("/api/annotations", json={"points": [[float(c), float(row)] for c in cols]})
    assert r.status_code == 200, r.text
    short = np.asarray(r.json()["annotation"]["points_world"])
    assert 2 <= len(short) < MAX_POLYLINE_POINTS
    assert np.linalg.norm(np.diff(short, axis=0), axis=1).max() <= 1.0 + 1e-6  # 1 mm spacing


def test_exception_store_limits_and_bounded_state(client, session):
    pts, frame = _zigzag(session, 200)
    line = session.drag(pts, [frame] * len(pts))
    assert len(line.points_world) == MAX_POLYLINE_POINTS
    from dataclasses import replace

    k = 1
    while session.total_points + MAX_POLYLINE_POINTS <= MAX_TOTAL_POINTS:
        session.add(replace(line, id=f"copy{k}"), refresh=False)
        k += 1
    assert session.total_points == MAX_TOTAL_POINTS
    with pytest.raises(StoreFullError):
        session.add(replace(line, id="one-too-many"))
    f, us, vs = _valid(session)
    r = client.post("/api/annotations", json={"u": float(us[0]), "v": float(vs[0])})
    assert r.status_code == 409 and str(MAX_TOTAL_POINTS) in r.json()["detail"]
    # the state every frame carries is bounded (the was 38 MB)
    t0 = time.monotonic()
    size = len(client.get("/api/state").content)
    assert time.monotonic() - t0 < 5.0
    assert size < 1_000_000, f"/api/state is {size} bytes at the limits"
    assert len(session.store) == k
    # the count bound: points only, up to MAX_ANNOTATIONS
    session.store.clear()
    u, v = next((float(a), float(b)) for a, b in zip(us, vs))
    point = session.click(u, v)
    for i in range(MAX_ANNOTATIONS - 1):
        session.add(replace(point, id=f"p{i}"), refresh=False)
    r = client.post("/api/annotations", json={"u": u, "v": v})
    assert r.status_code == 409 and str(MAX_ANNOTATIONS) in r.json()["detail"]
    assert len(session.store) == MAX_ANNOTATIONS and session.store.evicted == 0  # refused, never evicted
    session.store.clear()


def test_feature_requests_never_render_in_their_thread(session):
    """With the loop running, a request only wakes it: every frame is rendered by the loop's own thread."""
    rendered_by = []
    original = session.step

    def recording_step(*args, **kwargs):
        rendered_by.append(threading.current_thread().name)
        return original(*args, **kwargs)

    session.store.clear()
    session.step = recording_step
    try:
        c = TestClient(create_app(session, start_loop=True), base_url=BASE)
        with c:  # runs the lifespan: the loop starts, and stops on exit
            session.set_paused(True)
            f, us, vs = _valid(session)
            before = session.latest().index
            assert c.post("/api/annotations", json={"u": float(us[0]), "v": float(vs[0])}).status_code == 200
            assert c.post("/api/layers", json={"hud": False}).status_code == 200
            got = session.wait_frame(before, timeout_s=30.0)
            assert got is not None
        assert not session.running
    finally:
        del session.step
        session.set_paused(False)
        session.set_layers(hud=True)
        session.store.clear()
    assert rendered_by and set(rendered_by) == {"endoar-live-session"}


# ---------------------------------------------------------------------- class 4: Host, Origin, token
def test_exception_foreign_host_refused(client, session):
    for host in ("evil.example", "evil.example:8765", "127.0.0.1.evil.example", "a@127.0.0.1", "", "[::1"):
        for path in ("/", "/api/state", "/static/app.js", "/openapi.json"):
            r = client.get(path, headers={"Host": host})
            assert r.status_code == 403, (host, path, r.status_code)
        assert "Host" in r.json()["detail"]
        assert _ws_close_code(client, WS, {"Host": host}) == 1008
    r = client.post("/api/annotations", json={"u": 1.0, "v": 1.0}, headers={"Host": "rebound.example:8765"})
    assert r.status_code == 403 and len(session.store) == 0
    for host in ("127.0.0.1:8765", "localhost:8765", "LOCALHOST", "[::1]:8765"):
        assert client.get("/api/state", headers={"Host": host}).status_code == 200, host


def test_exception_foreign_origin_refused(client, session):
    f, us, vs = _valid(session)
    click = {"u": float(us[0]), "v": float(vs[0])}
    for origin in ("http://evil.example", "http://127.0.0.1:9999", "https://127.0.0.1:8765", "null",
                   "http://localhost:8765"):  # another origin of this machine is another site too
        r = client.post("/api/annotations", json=click, headers={"Origin": origin})
        assert r.status_code == 403 and "Origin" in r.json()["detail"], origin
        assert client.get("/api/state", headers={"Origin": origin}).status_code == 403
        assert _ws_close_code(client, WS, {"Origin": origin}) == 1008
    r = client.get("/api/frame.jpg", headers={"Sec-Fetch-Site": "cross-site", "Sec-Fetch-Mode": "no-cors"})
    assert r.status_code == 403  # an <img> on another site
    assert len(session.store) == 0
    # the page's own origin passes, on HTTP and on the WebSocket
    r = client.post("/api/annotations", json=click, headers={"Origin": BASE})
    assert r.status_code == 200, r.text
    with client.websocket_connect(WS, headers={"Origin": BASE}) as ws:
        assert ws.receive_json()["type"] == "frame"
    assert client.get("/", headers={"Sec-Fetch-Site": "cross-site", "Sec-Fetch-Mode": "navigate"}).status_code == 200


def test_feature_security_headers(client):
    r = client.get("/")
    assert r.headers["x-frame-options"] == "DENY"
    assert "frame-ancestors 'none'" in r.headers["content-security-policy"]
    assert r.headers["x-content-type-options"] == "nosniff"
    assert client.get("/api/state").headers["referrer-policy"] == "no-referrer"


def test_exception_token_guards_everything_off_loopback(session):
    base = "http://192.168.1.4:8765"
    c = TestClient(create_app(session, host="0.0.0.0", token="s3cret", start_loop=False), base_url=base)
    for path in ("/", "/static/app.js", "/static/app.css", "/openapi.json", "/api/state", "/api/annotations"):
        assert c.get(path).status_code == 401, path
        assert c.get(path, params={"token": "s3cret"}).status_code == 200, path
    page = c.get("/", params={"token": "s3cret"}).text
    assert '"/static/app.js?token=s3cret"' in page  # the page's own script loads with the token
    with pytest.raises(WebSocketDisconnect) as exc:
        with c.websocket_connect("ws://192.168.1.4:8765/ws") as ws:
            ws.receive_json()
    assert exc.value.code == 1008 and "token" in exc.value.reason
    # a wildcard bind answers to IP literals and this machine's name, not to a rebound DNS name
    assert c.get("/api/state", params={"token": "s3cret"}, headers={"Host": "10.0.0.7:8765"}).status_code == 200
    assert c.get("/api/state", params={"token": "s3cret"}, headers={"Host": "evil.example"}).status_code == 403
    c2 = TestClient(create_app(session, host="0.0.0.0", token="s3cret", start_loop=False,
                               allowed_hosts=["scope-cart.lan"]), base_url="http://scope-cart.lan:8765")
    assert c2.get("/api/state", params={"token": "s3cret"}).status_code == 200


def test_access_policy_hosts():
    lo = AccessPolicy("127.0.0.1")
    assert lo.host_allowed("localhost") and lo.host_allowed("::1") and not lo.host_allowed("10.0.0.7")
    one = AccessPolicy("192.168.1.4", token="t")
    assert one.host_allowed("192.168.1.4") and not one.host_allowed("10.0.0.7")
    assert not one.host_allowed("evil.example")


def test_exception_too_many_viewers(session):
    c = TestClient(create_app(session, start_loop=False, max_websockets=1), base_url=BASE)
    with c.websocket_connect(WS) as first:
        assert first.receive_json()["type"] == "frame"
        assert _ws_close_code(c, WS) == 1013


# ---------------------------------------------------------------------- CLI: busy port, first SIGTERM
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_exception_serve_busy_port(capsys):
    from endoar.cli.entry_points import main

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        port = taken.getsockname()[1]
        t0 = time.monotonic()
        code = main(["serve", "--port", str(port), "--size", "32x32"])
        assert time.monotonic() - t0 < 5.0  # refused before the twin is built
    out, err = capsys.readouterr()
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "--port" in lines[0] and "in use" in lines[0], err
    assert "Traceback" not in err and out == ""


@pytest.mark.skipif(threading.current_thread() is not threading.main_thread(), reason="signals need the main thread")
def test_feature_serve_stops_on_first_sigterm(session, capsys):
    """`endoar serve` in this process; once it answers, an over-limit POST, a viewer, then one SIGTERM: it returns.

    (`session` only warms the nasal twin's cache, so that the command starts in about a second.)"""
    import httpx2
    ws_sync = pytest.importorskip("websockets.sync.client")
    ws_connect = ws_sync.connect

    from endoar.cli.entry_points import main

    port = _free_port()
    seen = {}

    def drive():
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                if httpx2.get(f"http://127.0.0.1:{port}/api/state", timeout=2).status_code == 200:
                    break
            except httpx2.HTTPError:
                time.sleep(0.1)
        else:
            seen["error"] = "never came up"
        big = json.dumps({"points": [[1.0, 1.0]] * 20_000})
        seen["big"] = httpx2.post(f"http://127.0.0.1:{port}/api/annotations", content=big,
                                  headers={"Content-Type": "application/json"}, timeout=10).status_code
        viewer = ws_connect(f"ws://127.0.0.1:{port}/ws", open_timeout=10)  # a viewer stays connected
        seen["frame"] = json.loads(viewer.recv(timeout=10))["type"]
        seen["t_signal"] = time.monotonic()
        os.kill(os.getpid(), signal.SIGTERM)  # delivered to the main thread, where uvicorn listens

    previous = signal.signal(signal.SIGTERM, lambda *a: seen.setdefault("stray", True))  # never kill pytest
    try:
        t_start = time.monotonic()
        t = threading.Thread(target=drive, daemon=True)
        t.start()
        code = main(["serve", "--port", str(port), "--size", "48x48", "--fps", "8"])
        t_done = time.monotonic()
        t.join(10)
    finally:
        signal.signal(signal.SIGTERM, previous)
    _, err = capsys.readouterr()
    assert "error" not in seen, seen
    assert seen["big"] == 413 and seen["frame"] == "frame"
    assert code == 0, err
    assert t_done - seen["t_signal"] < 5.0  # the first SIGTERM stops it
    assert "stopped" in err and "Traceback" not in err
