"""The UI server over the live twin session: state, annotation placement on the wall, auth, bad input."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("fastapi")
pytest.importorskip("httpx2", reason="starlette's TestClient needs httpx2")

from fastapi.testclient import TestClient  # noqa: E402

from endoar.app.server import TokenAuth, create_app, is_loopback  # noqa: E402

BASE = "http://127.0.0.1:8765"  # as tests/app/conftest.py: the Host the server checks


def _valid_pixels(session, n, rng):
    f = session.latest()
    vs, us = np.nonzero(np.isfinite(f.depth_mm))
    idx = rng.choice(len(us), size=n, replace=False)
    return [(float(us[i]), float(vs[i])) for i in idx]


def test_state_endpoint(client, session):
    r = client.get("/api/state")
    assert r.status_code == 200
    s = r.json()
    assert s["status"] == "OK"
    assert s["frame"] == session.latest().index
    assert s["image_size"] == [96, 96]
    assert s["annotations"] == []
    assert s["pose_age_ms"] >= 0 and s["latency_ms"] > 0
    assert s["warnings"]["level"] in ("OK", "CAUTION", "DANGER")
    assert s["warnings"]["nearest_mm"] > 0
    assert set(s["layers"]) == {"annotations", "structures", "path", "hud"}
    assert s["depth_source"].startswith("oracle") and s["pose_source"].startswith("truth")  # said, not hidden
    np.testing.assert_allclose(s["tip_world_mm"], session.latest().world_from_camera[:3, 3], atol=1e-3)


def test_click_lands_on_airway_wall(client, session, rng):
    for u, v in _valid_pixels(session, 5, rng):
        r = client.post("/api/annotations", json={"u": u, "v": v})
        assert r.status_code == 200, r.text
        p = np.asarray(r.json()["annotation"]["points_world"])
        assert p.shape == (1, 3)
        assert float(session.anatomy.clearance_mm(p)[0]) < 0.1
        # and it projects back onto the clicked pixel in the frame it was made from
        proj = session.projected()[r.json()["annotation"]["id"]]
        np.testing.assert_allclose(proj["pixels_px"][0], [u, v], atol=0.05)
        assert proj["visible"] == [True]
    state = client.get("/api/state").json()
    assert len(state["annotations"]) == 5


def test_polyline_and_delete(client, session, rng):
    f = session.latest()
    vs, us = np.nonzero(np.isfinite(f.depth_mm))
    row = int(np.median(vs))
    cols = np.sort(us[vs == row])
    pts = [[float(c), float(row)] for c in cols[:20]]  # a dense drag, one sample per pixel
    r = client.post("/api/annotations", json={"points": pts, "frames": [f.index] * len(pts)})
    assert r.status_code == 200, r.text
    a = r.json()["annotation"]
    assert a["kind"] == "polyline" and len(a["points_world"]) >= 2
    # the drag samples lie on the wall; the resampled curve between them cuts short chords
    assert float(session.anatomy.clearance_mm(np.asarray(a["points_world"][:1]))[0]) < 0.1
    assert float(np.max(session.anatomy.clearance_mm(np.asarray(a["points_world"])))) < 0.3
    assert client.delete(f"/api/annotations/{a['id']}").status_code == 200
    assert client.delete(f"/api/annotations/{a['id']}").status_code == 404
    assert client.get("/api/state").json()["annotations"] == []


def test_layers_and_pause(client, session):
    r = client.post("/api/layers", json={"structures": False, "hud": False})
    assert r.status_code == 200
    assert r.json()["layers"] == {"annotations": True, "structures": False, "path": True, "hud": False}
    assert session.layers.structures is False and session.layers.target is False
    client.post("/api/layers", json={"structures": True, "hud": True})
    assert client.post("/api/pause", json={"paused": True}).json() == {"paused": True}
    i0 = session.latest().trajectory_index
    session.step()
    assert session.latest().trajectory_index == i0  # paused: the scope does not move
    client.post("/api/pause", json={"paused": False})
    session.step()
    assert session.latest().trajectory_index == (i0 + 1) % len(session.poses)


def test_bad_input(client, session):
    assert client.post("/api/annotations", json={"u": 3.0}).status_code == 422  # v missing
    assert client.post("/api/annotations", json={"u": "x", "v": 1}).status_code == 422
    assert client.post("/api/annotations", json={"u": 1, "v": 1, "points": [[1, 1], [2, 2]]}).status_code == 422
    assert client.post("/api/annotations", json={"points": [[1, 1]]}).status_code == 422
    assert client.post("/api/annotations", json={"u": 1, "v": 1, "colour": "red"}).status_code == 422
    assert client.post("/api/layers", json={"nope": True}).status_code == 422
    r = client.post("/api/annotations", json={"u": 500.0, "v": 3.0})
    assert r.status_code == 400 and "u in" in r.json()["detail"]
    f = session.latest()
    bad = np.argwhere(~np.isfinite(f.depth_mm))
    if len(bad):  # a pixel that sees no surface in range has no depth: refused, nothing stored
        v, u = bad[0]
        r = client.post("/api/annotations", json={"u": float(u), "v": float(v)})
        assert r.status_code == 400 and "depth" in r.json()["detail"]
    assert client.get("/api/triplanar/oblique.png").status_code == 404
    assert len(session.store) == 0


def test_triplanar_and_frame(client):
    for view in ("axial", "coronal", "sagittal"):
        r = client.get(f"/api/triplanar/{view}.png")
        assert r.status_code == 200 and r.content[:8] == b"\x89PNG\r\n\x1a\n"
    r = client.get("/api/frame.jpg")
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"


def test_websocket_pushes_latest_frame(client, session):
    session.step()
    with client.websocket_connect(BASE.replace("http", "ws") + "/ws") as ws:
        m = ws.receive_json()
    assert m["type"] == "frame" and m["frame"] == session.latest().index
    assert m["state"]["status"] == "OK" and len(m["data"]) > 100


# ---------------------------------------------------------------------- access token
def test_is_loopback():
    assert is_loopback("127.0.0.1") and is_loopback("localhost") and is_loopback("::1") and is_loopback("127.1.2.3")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.4") and not is_loopback("::")


def test_auth_dependency_directly():
    with pytest.raises(ValueError, match="token"):
        TokenAuth("0.0.0.0", None)
    open_auth = TokenAuth("127.0.0.1")
    assert not open_auth.required and open_auth.check({}, {})
    auth = TokenAuth("0.0.0.0", "s3cret")
    assert auth.required
    assert not auth.check({}, {})
    assert not auth.check({}, {"token": "wrong"})
    assert auth.check({}, {"token": "s3cret"})
    assert auth.check({"x-endoar-token": "s3cret"}, {})
    assert auth.check({"authorization": "Bearer s3cret"}, {})
    assert not auth.check({"authorization": "Bearer s3cre"}, {})


def test_token_enforced_on_http_and_websocket(session):
    # configured for a non-loopback host; TestClient binds nothing
    c = TestClient(create_app(session, host="0.0.0.0", token="s3cret", start_loop=False), base_url="http://192.168.1.4:8765")
    assert c.get("/api/state").status_code == 401
    assert c.get("/").status_code == 401
    assert c.get("/api/triplanar/axial.png").status_code == 401
    assert c.post("/api/annotations", json={"u": 1, "v": 1}).status_code == 401
    assert c.get("/api/state", params={"token": "nope"}).status_code == 401
    assert c.get("/api/state", params={"token": "s3cret"}).status_code == 200
    assert c.get("/api/state", headers={"Authorization": "Bearer s3cret"}).status_code == 200
    assert c.get("/", headers={"X-Endoar-Token": "s3cret"}).status_code == 200
    from starlette.websockets import WebSocketDisconnect

    with pytest.raises(WebSocketDisconnect) as exc:
        with c.websocket_connect("ws://192.168.1.4:8765/ws") as ws:
            ws.receive_json()
    assert exc.value.code == 1008
    session.step()
    with c.websocket_connect("ws://192.168.1.4:8765/ws?token=s3cret") as ws:
        assert ws.receive_json()["type"] == "frame"
    with pytest.raises(ValueError, match="token"):
        create_app(session, host="0.0.0.0", token=None, start_loop=False)
