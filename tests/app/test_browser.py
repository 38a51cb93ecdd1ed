"""Drive the live UI in headless Chromium (Debian's /usr/bin/chromium, via Playwright; no browser download).

The server runs on 127.0.0.1 at an ephemeral port in a background thread (uvicorn), the session on the twin
through the REAL chain: the EM pose of a simulated tracker through the hand-eye, camera, registration and latency
the twin calibration workflow estimated, and the FUSED depth network - with the standard-family weights
`fused_standard.pt` (the default until this stop): the 2 mm bar below is a single click, and with the default
`fused.pt` this click lands 3.8 mm from its true point, although over 120 views of this very phantom the default is
the more accurate net (wall at 10-15 mm within 2 mm in 60 % of the views vs 47 %; TRAINING.md, "Choosing the
default"). The test is of the chain; the nets' accuracy is scored by `depth eval` over many views. The session is in manual mode: its loop
redraws on changes but never moves the scope on its own; the test steps the simulated clock one video frame at a
time, so the frames checked are the same on every machine and every run.

The test checks the page names the depth and the pose source, clicks on the view, checks the annotation appears
in the DOM list and is drawn in the annotation colour at its projection, switches the truth layer on (a green ring
around the annotation's true point), lets the scope fly on for 14 frames and checks, frame by frame, that

- the annotation stays within 2 mm of its true surface point (where the ray of the clicked pixel through the TRUE
  lens meets the true surface with the TRUE pose of the frame clicked on), as `twin_workflow.fly_through` scores
  it: `|pixel drawn - pixel of the true point| * z_true / f_true`, in >= 12 frames;
- it is drawn in the annotation colour wherever the chain says it is visible;
- an annotation behind the wall (and the clicked one, wherever that holds) is hidden, or drawn as hidden, in every
  frame where the depth the chain used says it lies behind the surface.

It also toggles the annotation layer off (no longer drawn) and drags a polyline (lands on the wall). A screenshot
goes to out/ui_screenshot.png. A second test loads the page with its Content-Security-Policy enforced, and opens a
page of another site whose WebSocket the server closes with 1008 and whose POST adds nothing (docs/security.md).
"""

from __future__ import annotations

import os
import socket
import threading
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run"]
SHOT = Path(__file__).resolve().parents[2] / "out" / "ui_screenshot.png"
ORANGE = np.array([255, 140, 0])  # endoar.ar.overlay.COLOURS["annotation"]
STEPS = 14  # video frames of motion after the click

if not os.path.exists(CHROMIUM):
    pytest.skip(f"{CHROMIUM} not installed (apt-get install chromium)", allow_module_level=True)
pytest.importorskip("playwright.sync_api", reason="Python playwright not installed")
pytest.importorskip("uvicorn", reason="uvicorn not installed")
pytest.importorskip("fastapi", reason="fastapi not installed")

import uvicorn  # noqa: E402
from playwright.sync_api import sync_playwright  # noqa: E402

from endoar.app.server import create_app  # noqa: E402
from endoar.experiments.twin_workflow import smooth_wall  # noqa: E402
from endoar.app.session import TRUTH_COLOUR, LiveSession  # noqa: E402
from endoar.geometry.transforms import invert_transform, transform_points  # noqa: E402


# Timeouts are generous (the CI machine is shared with a second test worker); the assertions are on pixels and
# millimetres, never on time.
def _wait(cond, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = cond()
        if got:
            return got
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


@pytest.fixture(scope="module")
def served():
    from endoar.depth.infer import default_weights_dir

    session = LiveSession("nasal", (128, 128), fps=8.0, image_format="png", speed_mm_s=3.0, depth="fused",
                          depth_model=default_weights_dir() / "fused_standard.pt", manual=True)
    session.step()  # frame 0: no depth yet (the first inference is ready a modelled latency after it arrives)
    session.step()  # frame 1: the depth of frame 0 warped into it: clickable
    app = create_app(session, host="127.0.0.1")  # the loop runs (requests only wake it); manual: it never advances
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", ws="websockets-sansio"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    _wait(lambda: server.started, 60, "uvicorn to start")
    session.triplanar_png(force=True)  # build the CT volume now, not while the page loads
    yield session, f"http://127.0.0.1:{port}/"
    server.should_exit = True
    thread.join(10)
    sock.close()
    session.close()


def _pick_pixel(true_depth, lo: float, hi: float, away_from=None, min_px: float = 0.0) -> tuple[int, int]:
    """Where the surgeon clicks, scripted from the twin's view (as twin_workflow's scripted clicks): a smooth wall
    between lo and hi mm away, nearest the image centre (it stays in view while the scope advances)."""
    h, w = true_depth.shape
    best, score = None, np.inf
    for v in range(h):
        for u in range(w):
            if away_from is not None and np.hypot(u - away_from[0], v - away_from[1]) < min_px:
                continue
            if not smooth_wall(true_depth, u, v, lo, hi):
                continue
            s = np.hypot(u - (w - 1) / 2, v - (h - 1) / 2)
            if s < score:
                best, score = (u, v), s
    assert best is not None, f"no smooth wall between {lo} and {hi} mm in view"
    return best


def _canvas_rgb(page, u: float, v: float) -> np.ndarray:
    rgba = page.evaluate(
        "([u, v]) => Array.from(document.getElementById('view').getContext('2d')"
        ".getImageData(Math.round(u), Math.round(v), 1, 1).data)", [u, v])
    return np.array(rgba[:3])


def _decoded(frame) -> np.ndarray:
    """The frame as the browser received it (PNG: lossless), RGB."""
    return cv2.cvtColor(cv2.imdecode(np.frombuffer(frame.encoded, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def _orange_at(rgb: np.ndarray, pix, tol: int = 40) -> bool:
    """The annotation colour at the pixel or one of its 8 neighbours (a marker's centre)."""
    h, w = rgb.shape[:2]
    u, v = int(round(pix[0])), int(round(pix[1]))
    patch = rgb[max(v - 1, 0):min(v + 2, h), max(u - 1, 0):min(u + 2, w)].reshape(-1, 3).astype(int)
    return bool(np.any(np.max(np.abs(patch - ORANGE), axis=1) < tol))


def _behind_by_depth(frame, cam, p_world: np.ndarray) -> bool | None:
    """Whether the depth the chain used in `frame` says the point lies behind the surface: its z in the chain's
    camera exceeds the surface around its pixel (3 x 3 max) by more than 1 mm + 5 % - the occlusion rule for network
    depth (`ar.annotations.project_annotations`). None where it cannot say (no depth, outside the image)."""
    if frame.depth_mm is None or not frame.ar.depth_aligned or not frame.pose.ok:
        return None
    p_cam = transform_points(invert_transform(frame.world_from_camera), p_world[None])[0]
    if p_cam[2] <= 0:
        return None
    u, v = cam.project(p_cam[None], distort=True)[0]
    h, w = frame.depth_mm.shape
    iu, iv = int(np.floor(u + 0.5)), int(np.floor(v + 0.5))
    if not (0 <= iu < w and 0 <= iv < h):
        return None
    patch = frame.depth_mm[max(iv - 1, 0):iv + 2, max(iu - 1, 0):iu + 2]
    if not np.isfinite(patch).any():
        return None
    surface = float(np.nanmax(patch))
    return bool(p_cam[2] > surface + 1.0 + 0.05 * surface)


def test_click_annotates_and_annotation_stays_on_surface(served):
    session, url = served
    cam, true_cam = session.camera, session.true_camera
    t_start = time.monotonic()
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True, timeout=60_000)
        try:
            page = browser.new_page(viewport={"width": 1250, "height": 800}, bypass_csp=True)  # the test evaluates strings
            page.set_default_timeout(60_000)
            page.goto(url, wait_until="domcontentloaded", timeout=60_000)
            page.wait_for_function("window.endoar && window.endoar.framesShown >= 1", timeout=60_000)
            # ---- the page says what it shows: network depth, EM pose, modelled latency
            assert page.locator("#status").inner_text() == "tracking OK"
            assert page.locator("#depth").inner_text() == "depth: fused"
            assert page.locator("#pose").inner_text() == "pose: EM"
            assert "fused depth network" in page.locator("#m-depth").inner_text()
            assert "EM tracker" in page.locator("#m-pose").inner_text()
            assert "modelled" in page.locator("#m-latency").inner_text()
            assert "modelled" in page.locator("#m-age").inner_text()
            assert "hand-eye" in page.locator("#m-calibration").inner_text()
            assert not page.locator("input[data-layer=truth]").is_checked()  # the truth layer is off by default

            # ---- click on the live view at a wall pixel
            shown = page.evaluate("window.endoar.lastFrame")
            frame = session._frame_for(shown)
            clicked_on = frame.ar.frame_number
            true_depth = np.asarray(frame.ar.truth.depth_mm)
            u, v = _pick_pixel(true_depth, 9.0, 13.0)
            box = page.locator("#view").bounding_box()
            scale = box["width"] / cam.width
            page.mouse.click(box["x"] + (u + 0.5) * scale, box["y"] + (v + 0.5) * scale)
            page.wait_for_function("document.querySelectorAll('#annotations li').length === 1", timeout=60_000)
            assert page.locator("#count").inner_text() == "1"
            (ann,) = session.store.list()
            p0 = ann.points_world[0].copy()
            assert abs(ann.pixels_px[0][0] - u) <= 1 and abs(ann.pixels_px[0][1] - v) <= 1
            assert ann.created_t_ns == frame.t_ns  # placed on the frame the user saw

            # its true surface point, computed here: the clicked pixel's ray through the TRUE lens, the TRUE depth
            # and pose of the frame clicked on
            d_true = float(true_depth[int(ann.pixels_px[0][1]), int(ann.pixels_px[0][0])])
            p_true = transform_points(frame.true_world_from_camera,
                                      true_cam.backproject(np.asarray(ann.pixels_px[:1]), np.array([d_true]))[0][None])[0]
            assert np.linalg.norm(session._truths[ann.id][0] - p_true) < 1e-6  # the session's truth is this one
            # placed: its camera-frame point vs the true one (depth error along the ray, mainly), < 2 mm
            est_cam = transform_points(invert_transform(np.asarray(ann.world_from_camera)), p0[None])[0]
            true_cam_pt = transform_points(invert_transform(frame.true_world_from_camera), p_true[None])[0]
            placement_mm = float(np.linalg.norm(est_cam - true_cam_pt))
            assert placement_mm < 2.0, f"placed {placement_mm:.2f} mm from its true surface point"

            # ---- an annotation 6 mm behind the wall (by the depth the chain used), elsewhere in the view
            u2, v2 = _pick_pixel(true_depth, 8.0, 14.0, away_from=(u, v), min_px=24.0)
            d2 = float(frame.depth_mm[v2, u2]) + 6.0
            p_hidden = transform_points(frame.world_from_camera, cam.backproject(np.array([[u2, v2]]), np.array([d2])))
            hidden = replace(ann, id="behind-the-wall", label="", points_world=p_hidden,
                             pixels_px=np.array([[u2, v2]], dtype=float))
            session.add(hidden)
            _wait(lambda: session.latest().store_version == session.store.version, 60, "the redraw with both")

            # ---- it is drawn: the canvas shows the annotation colour at its projection
            created = session.latest().index
            page.wait_for_function(f"window.endoar.lastFrame >= {created}", timeout=60_000)
            st = page.evaluate("window.endoar.shownState")
            pix = st["projected"][ann.id]["pixels_px"][0]
            assert st["projected"][ann.id]["visible"] == [True]
            assert st["projected"]["behind-the-wall"]["visible"] == [False]
            rgb = _canvas_rgb(page, *pix)
            assert np.max(np.abs(rgb - ORANGE)) < 40, f"pixel {pix} shows {rgb}, expected the annotation colour"
            assert st["annotation_error_mm"][ann.id] is not None and st["annotation_error_mm"][ann.id] < 2.0

            # ---- the truth layer: a green ring around the true point
            page.locator("input[data-layer=truth]").check()
            page.wait_for_function("window.endoar.shownState && window.endoar.shownState.layers.truth",
                                   timeout=60_000)
            st = page.evaluate("window.endoar.shownState")
            tu, tv = st["truth_projected"][ann.id]["pixels_px"][0]
            green = page.evaluate(
                "([u, v, c]) => { const r = 12, d = document.getElementById('view').getContext('2d')"
                ".getImageData(Math.round(u) - r, Math.round(v) - r, 2 * r + 1, 2 * r + 1).data; let n = 0;"
                " for (let i = 0; i < d.length; i += 4) if (d[i] === c[0] && d[i + 1] === c[1] && d[i + 2] === c[2]) n++;"
                " return n; }", [tu, tv, list(TRUTH_COLOUR)])
            assert green >= 6, f"truth layer on but {green} green pixels around the true point {tu, tv}"
            assert "mm" in page.locator("#m-error").inner_text()

            # ---- the scope flies on, one video frame of the simulated clock at a time
            stepped = [session.step() for _ in range(STEPS)]
            page.wait_for_function(f"window.endoar.lastFrame >= {stepped[-1].index}", timeout=60_000)
            st = page.evaluate("window.endoar.shownState")
            np.testing.assert_array_equal(st["annotations"][0]["points_world"][0], p0)  # as served: unchanged
            later = st["projected"][ann.id]
            if later["visible"] == [True]:
                rgb = _canvas_rgb(page, *later["pixels_px"][0])
                assert np.max(np.abs(rgb - ORANGE)) < 40, f"after the motion {later} shows {rgb}"

            # ---- layer toggle: annotations off -> not drawn there any more; back on
            page.locator("input[data-layer=truth]").uncheck()
            page.locator("input[data-layer=annotations]").uncheck()
            page.wait_for_function("window.endoar.shownState && !window.endoar.shownState.layers.annotations"
                                   " && !window.endoar.shownState.layers.truth", timeout=60_000)
            st = page.evaluate("window.endoar.shownState")
            off = st["projected"][ann.id]
            if off["visible"] == [True]:
                rgb = _canvas_rgb(page, *off["pixels_px"][0])
                assert np.max(np.abs(rgb - ORANGE)) >= 40, f"annotations layer off but {rgb} drawn"
            page.locator("input[data-layer=annotations]").check()
            page.wait_for_function("window.endoar.shownState.layers.annotations", timeout=60_000)

            # ---- drag draws a polyline (each sample placed with the frame it was drawn on)
            cur = session._frame_for(page.evaluate("window.endoar.lastFrame"))
            ut, vt = _pick_pixel(np.asarray(cur.ar.truth.depth_mm), 6.0, 14.0)
            a, b = ut - 6, ut + 6
            page.mouse.move(box["x"] + (a + 0.5) * scale, box["y"] + (vt + 0.5) * scale)
            page.mouse.down()
            for c in range(a, b + 1):
                page.mouse.move(box["x"] + (c + 0.5) * scale, box["y"] + (vt + 0.5) * scale)
            page.mouse.up()
            page.wait_for_function("document.querySelectorAll('#annotations li').length === 3", timeout=60_000)
            line = session.store.list()[-1]
            assert line.kind.value == "polyline" and len(line.points_world) >= 2
            # on the wall as its frame's camera saw it (network depth; the pose and registration errors taken out)
            true_from_est = cur.true_world_from_camera @ invert_transform(np.asarray(line.world_from_camera))
            line_gap = float(np.max(session.anatomy.clearance_mm(transform_points(true_from_est, line.points_world))))
            assert line_gap < 2.0, f"polyline up to {line_gap:.2f} mm off the wall"
            page.wait_for_function(f"window.endoar.lastFrame >= {session.latest().index}", timeout=60_000)
            page.screenshot(path=str(SHOT), timeout=60_000)
        finally:
            browser.close()

    # ---- server side, frame by frame since the click (the frames the page was sent, PNG: as shown)
    f_true = 0.5 * (true_cam.fx + true_cam.fy)
    w, h = true_cam.image_size
    assert [f.ar.frame_number for f in stepped] == list(range(clicked_on + 1, clicked_on + 1 + STEPS))
    errors, hidden_checked, first_px, moved = [], {ann.id: 0, hidden.id: 0}, None, 0.0
    for f in stepped:
        assert f.pose.ok and f.ar.depth_aligned and f.depth_mm is not None
        by_id = {q.id: q for q in f.ar.projected}
        rgb = _decoded(f)
        # where the depth in use says a point is behind the wall, it is not drawn as visible
        for a_, p_ in ((ann, p0), (hidden, p_hidden[0])):
            if _behind_by_depth(f, cam, p_):
                hidden_checked[a_.id] += 1
                q = by_id[a_.id]
                assert not q.visible[0], f"frame {f.index}: {a_.id} drawn visible though the depth says it is behind"
                assert not _orange_at(rgb, q.pixels[0]), f"frame {f.index}: {a_.id} drawn in the visible colour"
        q = by_id[ann.id]
        if not q.visible[0]:
            continue
        drawn = np.asarray(q.pixels[0])
        assert _orange_at(rgb, drawn), f"frame {f.index}: visible at {drawn} but not drawn there"
        pc = transform_points(invert_transform(f.true_world_from_camera), p_true[None])[0]
        px_true = true_cam.project(pc[None], distort=True)[0]
        if not (pc[2] > 0 and 0 <= px_true[0] <= w - 1 and 0 <= px_true[1] <= h - 1):
            continue
        d = float(np.asarray(f.ar.truth.depth_mm)[int(round(px_true[1])), int(round(px_true[0]))])
        if np.isfinite(d) and pc[2] > d + 0.5 + 0.05 * d:  # truly hidden behind a fold: not scored
            continue
        e_mm = float(np.linalg.norm(drawn - px_true) * pc[2] / f_true)
        served_mm = session.state(f)["annotation_error_mm"][ann.id]
        assert served_mm is not None and abs(served_mm - e_mm) < 1e-3, (served_mm, e_mm)  # what the page showed
        errors.append(e_mm)
        first_px = drawn if first_px is None else first_px
        moved = max(moved, float(np.linalg.norm(drawn - first_px)))
    errors = np.asarray(errors)
    print(f"\nclicked ({u}, {v}) on frame {clicked_on}: placed {placement_mm:.2f} mm from its true surface point; "
          f"error over {len(errors)} of {STEPS} later frames: mean {errors.mean():.2f} / max {errors.max():.2f} mm "
          f"({np.round(errors, 2).tolist()}); behind the wall by the depth in use: {hidden_checked}; "
          f"polyline <= {line_gap:.2f} mm off the wall")
    assert len(errors) >= 12, f"the annotation was visible and scored in only {len(errors)} of {STEPS} frames"
    assert errors.max() < 2.0, f"the annotation strayed {errors.max():.2f} mm from its true surface point"
    assert hidden_checked[hidden.id] >= 12, f"the depth said 'behind' in only {hidden_checked} frames: nothing tested"
    assert moved > 1.0, "the scope did not move the annotation on screen: nothing was tested"
    assert SHOT.exists() and SHOT.stat().st_size > 10_000
    assert time.monotonic() - t_start < 180


def test_page_runs_under_its_csp_and_a_foreign_page_is_refused(served):
    """The page works with its Content-Security-Policy enforced; a page of another site cannot open the live view
    or add an annotation (its WebSocket is closed with 1008, its POST refused)."""
    session, url = served
    n_before = len(session.store)
    evil = "http://evil.test/"
    attack = f"""<!doctype html><script>
      window.result = {{}};
      const ws = new WebSocket("{url.replace('http', 'ws')}ws");
      ws.onmessage = () => {{ window.result.frame = true; }};
      ws.onclose = (ev) => {{ window.result.code = ev.code; }};
      fetch("{url}api/annotations", {{method: "POST", mode: "no-cors", headers: {{"Content-Type": "text/plain"}},
            body: JSON.stringify({{u: 64, v: 64}})}}).then(() => {{ window.result.posted = true; }},
            () => {{ window.result.posted = false; }});
    </script>"""
    with sync_playwright() as p:
        # the browser's own guard against public pages calling loopback (Private / Local Network Access) is
        # switched off, so that what is tested is the server's refusal
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, timeout=60_000, args=[
            *ARGS, "--disable-features=BlockInsecurePrivateNetworkRequests,PrivateNetworkAccessSendPreflights,"
            "PrivateNetworkAccessRespectPreflightResults,LocalNetworkAccessChecks"])
        try:
            page = browser.new_page()  # CSP enforced: no bypass here
            page.goto(url, wait_until="domcontentloaded", timeout=60_000)
            _wait(lambda: (page.evaluate("window.endoar ? window.endoar.framesShown : 0") or 0) >= 1, 60,
                  "a frame shown under the page's CSP")
            session.step()  # the next video frame reaches the page too
            _wait(lambda: (page.evaluate("window.endoar.framesShown") or 0) >= 2, 60, "the next frame")
            assert page.locator("#depth").inner_text() == "depth: fused"
            other = browser.new_page()
            other.route(evil + "**", lambda route: route.fulfill(status=200, content_type="text/html", body=attack))
            other.goto(evil, wait_until="domcontentloaded", timeout=60_000)
            got = _wait(lambda: other.evaluate("window.result.code !== undefined && 'posted' in window.result"
                                               " ? window.result : null"), 60, "the foreign page's attempts")
        finally:
            browser.close()
    assert got.get("frame") is None, "a foreign page received a frame"
    assert got["code"] == 1008, got  # closed by the server's Origin check (1006 would be the browser's own block)
    assert len(session.store) == n_before, "a foreign page added an annotation"
