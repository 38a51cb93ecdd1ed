"""The UI server over the live twin session (the real chain: EM pose, calibrated; oracle depth here): state,
annotation placement on the wall, auth, bad input."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("fastapi")
pytest.importorskip("httpx2", reason="starlette's TestClient needs httpx2")

from fastapi.testclient import TestClient  # noqa: E402

from endoar.app.server import TokenAuth, create_app, is_loopback  # noqa: E402
from endoar.geometry.transforms import invert_transform, transform_points  # noqa: E402

BASE = "http://127.0.0.1:8765"  # as tests/app/conftest.py: the Host the server checks


def _valid_pixels(session, n, rng):
    f = session.latest()
    vs, us = np.nonzero(np.isfinite(f.depth_mm))
    idx = rng.choice(len(us), size=n, replace=False)
    return [(float(us[i]), float(vs[i])) for i in idx]


def _in_true_world(session, ann) -> np.ndarray:
    """The annotation's points as its frame's camera saw them, put into the twin's true world with that frame's
    TRUE pose: on the airway wall when the depth was right (the EM pose and registration errors taken out)."""
    f = next(f for f in session._history.values() if f.t_ns == ann.created_t_ns)
    true_from_est = f.true_world_from_camera @ invert_transform(np.asarray(ann.world_from_camera))
    return transform_points(true_from_est, np.asarray(ann.points_world))


def test_state_endpoint(client, session):
    r = client.get("/api/state")
    assert r.status_code == 200
    s = r.json()
    assert s["status"] == "OK"
    assert s["frame"] == session.latest().index
    assert s["image_size"] == [96, 96]
    assert s["annotations"] == []
    assert s["pose_age_ms"] >= 0 and s["pose_age_label"] == "modelled"
    assert s["latency_ms"] > 0 and s["latency_label"] == "modelled"  # the twin's simulated clock
    assert s["warnings"]["level"] in ("OK", "CAUTION", "DANGER")
    assert s["warnings"]["nearest_mm"] > 0
    assert set(s["layers"]) == {"annotations", "structures", "path", "hud", "truth"}
    assert s["layers"]["truth"] is False  # off by default
    # what the view shows is said, not hidden: the oracle depth of this fixture, the EM pose through the calibration
    assert s["depth_source"] == "oracle" and "oracle" in s["depth_label"]
    assert s["pose_source"] == "em" and "EM tracker" in s["pose_label"]
    assert s["chain"]["calibration"] == {"handeye": "given", "registration": "given", "camera": "given"}
    assert s["chain"]["compensation"] == "estimated"
    assert abs(s["calibration"]["latency"]["estimate_ms"] - 80.0) < 5.0
    assert s["calibration"]["registration"]["fre_mm"] < 2.0
    assert 0 < s["pose_error_mm"] < 3.0  # EM noise + calibration + registration: not the truth
    np.testing.assert_allclose(s["tip_world_mm"], session.latest().world_from_camera[:3, 3], atol=1e-3)
    assert s["annotation_error_mm"] == {} and s["annotation_error_max_mm"] is None


def test_click_lands_on_airway_wall(client, session, rng):
    for u, v in _valid_pixels(session, 5, rng):
        r = client.post("/api/annotations", json={"u": u, "v": v})
        assert r.status_code == 200, r.text
        a = r.json()["annotation"]
        p = np.asarray(a["points_world"])
        assert p.shape == (1, 3)
        ann = session.store.get(a["id"])
        assert float(session.anatomy.clearance_mm(_in_true_world(session, ann))[0]) < 0.3
        # and it projects back onto the clicked pixel in the frame it was made from
        proj = session.projected()[a["id"]]
        np.testing.assert_allclose(proj["pixels_px"][0], [u, v], atol=0.05)
        assert proj["visible"] == [True]
    state = client.get("/api/state").json()
    assert len(state["annotations"]) == 5
    assert len(state["annotation_error_mm"]) == 5 and state["annotation_error_max_mm"] < 0.5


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
    on_wall = session.anatomy.clearance_mm(_in_true_world(session, session.store.get(a["id"])))
    assert float(on_wall[0]) < 0.3 and float(np.max(on_wall)) < 0.5
    assert client.delete(f"/api/annotations/{a['id']}").status_code == 200
    assert client.delete(f"/api/annotations/{a['id']}").status_code == 404
    assert client.get("/api/state").json()["annotations"] == []


def test_layers_and_pause(client, session):
    r = client.post("/api/layers", json={"structures": False, "hud": False})
    assert r.status_code == 200
    assert r.json()["layers"] == {"annotations": True, "structures": False, "path": True, "hud": False,
                                  "truth": False}
    assert session.layers.structures is False and session.layers.target is False
    assert session.runner.pipeline.layers.structures is False  # the chain draws with them
    client.post("/api/layers", json={"structures": True, "hud": True})
    assert client.post("/api/pause", json={"paused": True}).json() == {"paused": True}
    i0 = session.latest().trajectory_index
    session.step()
    assert session.latest().trajectory_index == i0  # paused: the scope does not move
    client.post("/api/pause", json={"paused": False})
    session.step()
    assert session.latest().trajectory_index == (i0 + 1) % len(session.poses)


def test_truth_layer_drawn_beside_the_annotation(client, session):
    f = session.latest()
    vs, us = np.nonzero(np.isfinite(f.depth_mm))
    k = int(np.argmin(np.hypot(us - 48, vs - 48)))
    r = client.post("/api/annotations", json={"u": float(us[k]), "v": float(vs[k]), "frame": f.index})
    assert r.status_code == 200, r.text
    aid = r.json()["annotation"]["id"]
    plain = session.latest()
    assert client.post("/api/layers", json={"truth": True}).json()["layers"]["truth"] is True
    try:
        shown = session.latest()
        assert shown.index > plain.index and shown.layers["truth"]
        import cv2

        def rgb(frame):
            return cv2.cvtColor(cv2.imdecode(np.frombuffer(frame.encoded, np.uint8), cv2.IMREAD_COLOR),
                                cv2.COLOR_BGR2RGB).astype(int)

        changed = np.any(rgb(shown) != rgb(plain), axis=2)
        green = (rgb(shown)[..., 1] > 200) & (rgb(shown)[..., 0] < 80) & (rgb(shown)[..., 2] < 80)
        st = client.get("/api/state").json()
        tu, tv = st["truth_projected"][aid]["pixels_px"][0]
        ys, xs = np.nonzero(changed & green)
        assert len(xs) and np.max(np.hypot(xs - tu, ys - tv)) < 8, "the truth ring is not around the true point"
        assert st["annotation_error_mm"][aid] is not None and st["annotation_error_mm"][aid] < 0.5
    finally:
        session.set_layers(truth=False)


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
    # a pixel that sees no surface in range, nor do its neighbours (the chain takes the median depth of the 5 x 5
    # pixels around a click), has no depth: refused, nothing stored
    invalid = ~np.isfinite(np.pad(f.depth_mm, 2, constant_values=np.nan))
    none_near = np.lib.stride_tricks.sliding_window_view(invalid, (5, 5)).all(axis=(2, 3))
    bad = np.argwhere(none_near)
    if len(bad):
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
    assert m["state"]["depth_source"] == "oracle" and m["state"]["pose_source"] == "em"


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
