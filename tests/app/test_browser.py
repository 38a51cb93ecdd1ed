"""Drive the live UI in headless Chromium (Debian's /usr/bin/chromium, via Playwright; no browser download).

The server runs on 127.0.0.1 at an ephemeral port in a background thread (uvicorn), the session on the
twin with oracle depth. The test clicks on the live view, checks the annotation appears in the DOM
list and is drawn in the annotation colour at its projection, lets the simulated scope fly on, and
checks the annotation stays put: world point unchanged, its drawn pixel within 2 px of the ground-truth
projection in every later frame, never in front of the wall along the camera ray (exact ray cast), drawn
while hidden behind a fold in at most 20 % of frames, and the browser still shows the annotation colour
there. It also toggles the annotation layer off (no longer drawn) and drags a polyline (lands on the wall). A screenshot goes to out/ui_screenshot.png.
A second test loads the page with its Content-Security-Policy enforced, and opens a page of another site whose
WebSocket the server closes with 1008 and whose POST adds nothing (docs/security.md).
"""

from __future__ import annotations

import os
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run"]
SHOT = Path(__file__).resolve().parents[2] / "out" / "ui_screenshot.png"
ORANGE = np.array([255, 140, 0])  # endoar.ar.overlay.COLOURS["annotation"]

if not os.path.exists(CHROMIUM):
    pytest.skip(f"{CHROMIUM} not installed (apt-get install chromium)", allow_module_level=True)
pytest.importorskip("playwright.sync_api", reason="Python playwright not installed")
pytest.importorskip("uvicorn", reason="uvicorn not installed")
pytest.importorskip("fastapi", reason="fastapi not installed")

import uvicorn  # noqa: E402
from playwright.sync_api import sync_playwright  # noqa: E402

from endoar.app.server import create_app  # noqa: E402
from endoar.app.session import LiveSession  # noqa: E402
from endoar.geometry.transforms import invert_transform  # noqa: E402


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
    session = LiveSession("nasal", (128, 128), fps=8.0, image_format="png", speed_mm_s=3.0)
    # paused from its first frame: the click lands on trajectory frame 0 however long the page takes to load, so
    # the frames checked after it are the same on every machine (the test resumes the scope after the click)
    session.set_paused(True)
    app = create_app(session, host="127.0.0.1")
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", ws="websockets-sansio"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    _wait(lambda: server.started, 60, "uvicorn to start")
    session.triplanar_png(force=True)  # build the CT volume now, not while the page loads
    _wait(lambda: session.latest() is not None, 60, "the first frame")
    yield session, f"http://127.0.0.1:{port}/"
    server.should_exit = True
    thread.join(10)
    sock.close()
    session.close()


def _pick_pixel(frame) -> tuple[int, int]:
    """A pixel of the central image region with valid depth around it, about 16 mm away (it stays in view for a while as the scope advances)."""
    d = frame.depth_mm
    h, w = d.shape
    best, score = None, np.inf
    for v in range(int(0.3 * h), int(0.7 * h)):
        for u in range(int(0.3 * w), int(0.7 * w)):
            patch = d[v - 3:v + 4, u - 3:u + 4]
            if not np.all(np.isfinite(patch)):
                continue
            s = abs(float(d[v, u]) - 16.0)
            if s < score:
                best, score = (u, v), s
    assert best is not None, "no pixel with valid depth in the central region"
    return best


def _canvas_rgb(page, u: float, v: float) -> np.ndarray:
    rgba = page.evaluate(
        "([u, v]) => Array.from(document.getElementById('view').getContext('2d')"
        ".getImageData(Math.round(u), Math.round(v), 1, 1).data)", [u, v])
    return np.array(rgba[:3])


def test_click_annotates_and_annotation_stays_on_surface(served):
    session, url = served
    cam = session.camera
    t_start = time.monotonic()
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True, timeout=60_000)
        try:
            page = browser.new_page(viewport={"width": 1150, "height": 760}, bypass_csp=True)  # the test evaluates strings
            page.set_default_timeout(60_000)
            page.goto(url, wait_until="domcontentloaded", timeout=60_000)
            page.wait_for_function("window.endoar && window.endoar.framesShown >= 3", timeout=60_000)
            assert page.locator("#status").inner_text() == "tracking OK"

            # ---- click on the live view at a pixel with depth
            shown = page.evaluate("window.endoar.lastFrame")
            frame = session._frame_for(shown)
            u, v = _pick_pixel(frame)
            box = page.locator("#view").bounding_box()
            scale = box["width"] / cam.width
            page.mouse.click(box["x"] + (u + 0.5) * scale, box["y"] + (v + 0.5) * scale)
            page.wait_for_function("document.querySelectorAll('#annotations li').length === 1", timeout=60_000)
            assert page.locator("#count").inner_text() == "1"
            (ann,) = session.store.list()
            session.set_paused(False)  # the scope flies on from the frame clicked on
            p0 = ann.points_world[0].copy()
            assert abs(ann.pixels_px[0][0] - u) <= 1 and abs(ann.pixels_px[0][1] - v) <= 1
            assert float(session.anatomy.clearance_mm(p0[None])[0]) < 0.1  # on the airway wall

            # ---- it is drawn: the canvas shows the annotation colour at its projection
            created = session.latest().index
            page.wait_for_function(f"window.endoar.lastFrame > {created}", timeout=60_000)
            st = page.evaluate("window.endoar.shownState")
            pix = st["projected"][ann.id]["pixels_px"][0]
            assert st["projected"][ann.id]["visible"] == [True]
            rgb = _canvas_rgb(page, *pix)
            assert np.max(np.abs(rgb - ORANGE)) < 40, f"pixel {pix} shows {rgb}, expected the annotation colour"

            # ---- the scope flies on; the annotation stays on the surface
            _wait(lambda: session.latest().index >= created + 14, 60, "14 more frames")
            page.wait_for_function(f"window.endoar.lastFrame >= {created + 12}", timeout=60_000)
            st = page.evaluate("window.endoar.shownState")
            np.testing.assert_array_equal(st["annotations"][0]["points_world"][0], p0)  # as served  # world point unchanged
            later = st["projected"][ann.id]
            if later["visible"] == [True]:
                rgb = _canvas_rgb(page, *later["pixels_px"][0])
                assert np.max(np.abs(rgb - ORANGE)) < 40, f"after the motion {later} shows {rgb}"

            # ---- layer toggle: annotations off -> not drawn there any more; back on
            page.locator("input[data-layer=annotations]").uncheck()
            page.wait_for_function("window.endoar.shownState && !window.endoar.shownState.layers.annotations",
                                   timeout=60_000)
            st = page.evaluate("window.endoar.shownState")
            off = st["projected"][ann.id]
            if off["visible"] == [True]:
                rgb = _canvas_rgb(page, *off["pixels_px"][0])
                assert np.max(np.abs(rgb - ORANGE)) >= 40, f"annotations layer off but {rgb} drawn"
            page.locator("input[data-layer=annotations]").check()
            page.wait_for_function("window.endoar.shownState.layers.annotations", timeout=60_000)

            # ---- drag draws a polyline (each sample placed with the frame it was drawn on)
            cur = session._frame_for(page.evaluate("window.endoar.lastFrame"))
            row = int(np.median(np.nonzero(np.isfinite(cur.depth_mm))[0]))
            cols = np.nonzero(np.isfinite(cur.depth_mm[row]))[0]
            a, b = int(cols[len(cols) // 4]), int(cols[len(cols) // 4]) + 12
            page.mouse.move(box["x"] + (a + 0.5) * scale, box["y"] + (row + 0.5) * scale)
            page.mouse.down()
            for c in range(a, b + 1):
                page.mouse.move(box["x"] + (c + 0.5) * scale, box["y"] + (row + 0.5) * scale)
            page.mouse.up()
            page.wait_for_function("document.querySelectorAll('#annotations li').length === 2", timeout=60_000)
            line = session.store.list()[-1]
            assert line.kind.value == "polyline" and len(line.points_world) >= 2
            assert float(np.max(session.anatomy.clearance_mm(line.points_world))) < 0.5
            page.wait_for_function(f"window.endoar.lastFrame > {session.latest().index}", timeout=60_000)
            page.screenshot(path=str(SHOT), timeout=60_000)
        finally:
            browser.close()

    # server side, frame by frame since the click: drawn pixel vs ground-truth projection, and the
    # true surface seen at that pixel is the annotated point
    frames = [session._history[i] for i in sorted(session._history) if i > created]
    assert len(frames) >= 12
    checked, moved, behind = 0, 0.0, 0
    first_px = None
    for f in frames:
        proj = session.projected(f)[ann.id]
        if not proj["visible"][0]:
            continue
        drawn = np.asarray(proj["pixels_px"][0])
        p_cam = invert_transform(f.world_from_camera) @ np.r_[p0, 1.0]
        truth = cam.project(p_cam[None, :3], distort=True)[0]
        assert np.linalg.norm(drawn - truth) < 2.0
        # the point is what the scope sees in that direction: the first wall hit along the ray from the camera
        # centre towards the annotation is the annotation itself (exact ray cast, no pixel grid involved)
        c = f.world_from_camera[:3, 3]
        ray = (p0 - c) / np.linalg.norm(p0 - c)
        hits, _, _ = session.anatomy.airway.ray.intersects_location(c[None], ray[None], multiple_hits=False)
        assert len(hits), f"frame {f.index}: the ray towards the annotation hits no wall"
        gap = float(np.linalg.norm(hits[0] - c) - np.linalg.norm(p0 - c))
        # never in front of the wall (floating in the air: an anchoring error)
        assert gap < 0.5, f"frame {f.index}: first wall hit {gap:+.2f} mm beyond the annotation along the ray"
        # just behind a fold's edge it may still be drawn: the occlusion test is lenient by design (3 x 3
        # max of the depth + 1 mm + 5 %, for network depth); count those
        behind += gap < -0.5
        first_px = drawn if first_px is None else first_px
        moved = max(moved, float(np.linalg.norm(drawn - first_px)))
        checked += 1
    print(f"annotation visible in {checked} of {len(frames)} later frames, behind a fold in {behind}")
    assert checked >= 10, f"annotation visible in only {checked} of {len(frames)} later frames"
    assert behind <= 0.2 * checked, f"drawn although behind the wall in {behind} of {checked} frames"
    assert moved > 1.0, "the scope did not move the annotation on screen: nothing was tested"
    assert SHOT.exists() and SHOT.stat().st_size > 10_000
    assert time.monotonic() - t_start < 60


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
            _wait(lambda: (page.evaluate("window.endoar ? window.endoar.framesShown : 0") or 0) >= 2, 60,
                  "frames shown under the page's CSP")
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
