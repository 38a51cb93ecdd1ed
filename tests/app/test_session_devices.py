"""The browser session on *devices* (`LiveSession.from_devices`, `endoar serve --video ... --tracker ...`): the
`device_runner` of `ar run` (wall clock, threads) fed by a video file of the twin read back through OpenCV and a
simulated (real-time) or recorded EM tracker. The page says which pose and depth it shows, there is no truth
(null, never a made-up number), clicks anchor on the wall, and a tracker that drops out or fails is flagged
in the state, never a crash of the server."""

from __future__ import annotations

import json
import time

import cv2
import numpy as np
import pytest

from endoar.devices.em import DEFAULT_TRACKER_FROM_WORLD, EMToolSpec, SensorCoils, SimulatedEMTracker
from endoar.devices.video import SimulatedEndoscopeSource, VideoCaptureSource
from endoar.errors import DeviceError
from endoar.geometry.transforms import invert_transform

SIZE = (64, 64)
FPS = 25.0
N_FRAMES = 40  # 1.6 s of video
TOOL = "Scope"
WORLD_FROM_TRACKER = invert_transform(np.asarray(DEFAULT_TRACKER_FROM_WORLD))
BASE = "http://127.0.0.1:8765"  # the Host the server checks


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """(folder, scene, trajectory, {frame_number: true depth}): scope.avi (the twin rendered, lossless),
    tracking.mcap (its EM stream), camera.json, handeye.txt, registration.txt."""
    from endoar.io.mcap import McapRecorder
    from endoar.twin.scene import TwinScene
    from endoar.twin.trajectories import forward_backward

    d = tmp_path_factory.mktemp("serve_devices")
    scene = TwinScene.nasal(seed=0, image_size=SIZE)
    traj = forward_backward(scene.anatomy, speed_mm_s=3.0, rate_hz=FPS, amplitude_mm=2.4, cycles=1,
                            start_fraction=0.3)
    writer = cv2.VideoWriter(str(d / "scope.avi"), cv2.VideoWriter_fourcc(*"FFV1"), FPS, SIZE)
    if not writer.isOpened():  # pragma: no cover - OpenCV builds without FFV1
        writer = cv2.VideoWriter(str(d / "scope.avi"), cv2.VideoWriter_fourcc(*"MJPG"), FPS, SIZE)
    depth = {}
    with SimulatedEndoscopeSource(scene, traj, t0_ns=0, duration_s=(N_FRAMES - 1) / FPS) as sim:
        for frame, twin in sim.iter_with_truth():
            depth[frame.frame_number] = twin.depth_mm
            writer.write(cv2.cvtColor(frame.image, cv2.COLOR_RGB2BGR))
    writer.release()
    with McapRecorder(d / "tracking.mcap") as rec, _em(scene, traj) as em:
        for sample in em:
            rec.write_tracking(sample)
    scene.camera.save_json(d / "camera.json")
    np.savetxt(d / "handeye.txt", scene.endoscope.sensor_from_camera)
    np.savetxt(d / "registration.txt", WORLD_FROM_TRACKER)
    yield d, scene, traj, depth
    scene.close()


def _em(scene, traj, **kw) -> SimulatedEMTracker:
    return SimulatedEMTracker(traj, tools={TOOL: EMToolSpec(SensorCoils.six_dof(), scene.endoscope.camera_from_sensor)},
                              noise=None, **kw)


class FailingTracker:
    """A tracker Source that delivers `n` samples of `inner`, then fails (a cable pulled)."""

    def __init__(self, inner, n: int) -> None:
        self.inner, self.n = inner, n

    def __enter__(self):
        self.inner.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self.inner.__exit__(*exc)

    def __iter__(self):
        for i, sample in enumerate(self.inner):
            if i >= self.n:
                raise DeviceError("tracker: connection lost (test)")
            yield sample


def _session(recorded, tracker, **kw):
    from endoar.app.session import LiveSession

    d, scene, _traj, depth = recorded
    devices = dict(video=VideoCaptureSource(d / "scope.avi", realtime=True), tracker=tracker, camera=scene.camera,
                   sensor_from_camera=scene.endoscope.sensor_from_camera, world_from_tracker=WORLD_FROM_TRACKER,
                   tool=TOOL, estimator=lambda image, k: depth[k], depth_source="oracle", wait_ms=60.0,
                   delay_line=True)
    return LiveSession.from_devices(devices, fps=8.0, image_format="png", manual=True,
                                    sources={"video": "scope.avi", "tracker": "simulated EM"}, **kw)


def _client(session):
    pytest.importorskip("fastapi")
    pytest.importorskip("httpx2", reason="starlette's TestClient needs httpx2")
    from fastapi.testclient import TestClient

    from endoar.app.server import create_app

    return TestClient(create_app(session, start_loop=False), base_url=BASE)


def _until(session, predicate, timeout_s: float = 20.0):
    """Step the session (newest processed frame each time) until `predicate(frame)`; the frame, else fail."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        f = session.step(timeout_s=0.5)
        if f is not None and predicate(f):
            return f
    raise AssertionError("no such frame within the timeout")


def _wall_pixel(depth) -> tuple[float, float]:
    h, w = depth.shape
    for u, v in ((w * 0.35, h * 0.35), (w * 0.65, h * 0.35), (w * 0.35, h * 0.65), (w * 0.65, h * 0.65), (w / 2, h / 2)):
        if np.isfinite(depth[int(v), int(u)]) and 2.0 < depth[int(v), int(u)] < 20.0:
            return float(round(u)), float(round(v))
    raise AssertionError("no wall pixel")


def test_feature_device_session_through_the_http_api(recorded):
    d, scene, traj, _depth = recorded
    session = _session(recorded, _em(scene, traj, realtime=True, duration_s=(N_FRAMES - 1) / FPS))
    try:
        assert session.on_devices and session.latest() is None
        client = _client(session)
        st = client.get("/api/state").json()  # before the first frame: the keys, nothing made up
        assert st["status"] == "NO FRAME" and st["frame"] is None
        f = _until(session, lambda f: f.pose.ok and f.ar.depth_aligned)
        st = client.get("/api/state").json()
        # what the view shows, said truthfully: the simulated EM tracker, the depth given, measured latencies
        assert st["pose_source"] == "em-sim" and "simulated EM tracker" in st["pose_label"]
        assert st["depth_source"] == "oracle"
        assert st["latency_label"] == "measured" and st["pose_age_label"] == "measured"
        assert st["chain"]["calibration"] == {"handeye": "given", "registration": "given", "camera": "given"}
        assert st["chain"]["display_size"] == list(SIZE) and st["chain"]["video_latency"] is None
        assert st["calibration"] == {"source": "given"}
        # no truth on devices: the keys are there, null or empty, never a number
        assert st["truth_available"] is False
        for key in ("pose_error_mm", "true_tip_world_mm", "annotation_error_max_mm", "trajectory_length"):
            assert key in st and st[key] is None
        assert st["annotation_error_mm"] == {} and st["truth_projected"] == {}
        assert st["sources"]["video"]["status"] in ("running", "ended") and st["sources"]["video"]["error"] is None
        assert st["sources"]["tracker"]["given"] == "simulated EM" and st["sources"]["tracker"]["items"] > 0
        assert st["status"] == "OK" and st["latency_ms"] > 0
        # a click on the wall of the frame the user saw: anchored there in later frames
        u, v = _wall_pixel(f.depth_mm)
        r = client.post("/api/annotations", json={"u": u, "v": v, "frame": f.index})
        assert r.status_code == 200, r.text
        ann = session.store.list()[0]
        later = _until(session, lambda g: g.index > f.index and g.ar.frame_number > f.ar.frame_number + 2
                       and g.pose.ok)
        drawn = session.projected(later)[ann.id]
        p_cam = (invert_transform(traj.world_from_camera[later.ar.frame_number]) @ np.r_[ann.points_world[0], 1.0])
        truth_px = scene.camera.project(p_cam[None, :3], distort=True)[0]
        # the wall clock stamps both threads on the host: within a few px at 64 x 64 (the device chain's own
        # anchoring is tested to 0.1 px frame by frame in tests/pipeline/test_device_runner.py)
        assert np.linalg.norm(np.asarray(drawn["pixels_px"][0]) - truth_px) < 3.0
        st = client.get("/api/state").json()
        assert st["annotation_error_mm"] == {} and st["annotation_error_max_mm"] is None
        # no volume without a plan: 404, the server lives on
        assert client.get("/api/triplanar/axial.png").status_code == 404
        assert client.get("/api/frame.jpg").status_code == 200
        assert client.post("/api/layers", json={"truth": True}).status_code == 200  # nothing to draw: no error
    finally:
        session.close()
    assert not session.runner.running


def test_feature_tracker_dropout_is_flagged_not_a_crash(recorded):
    """The tracker ends after 0.3 s while the video goes on (a tracker that drops out), and one that fails
    outright: the pose goes stale (the stale banner, clicks refused 400), the state says which source."""
    d, scene, traj, _depth = recorded
    session = _session(recorded, _em(scene, traj, realtime=True, duration_s=0.3))
    try:
        client = _client(session)
        f = _until(session, lambda f: not f.pose.ok and f.ar.frame_number > 12)
        st = client.get("/api/state").json()
        assert st["status"] in ("STALE", "MISSING") and st["sources"]["tracker"]["status"] == "ended"
        r = client.post("/api/annotations", json={"u": 32.0, "v": 32.0, "frame": f.index})
        assert r.status_code == 400 and "tracking" in r.json()["detail"]
        assert tuple(f.ar.overlay[SIZE[1] // 2, 0]) == (230, 20, 20)  # the stale border
    finally:
        session.close()
    failing = _session(recorded, FailingTracker(_em(scene, traj, realtime=True, duration_s=1.0), 5))
    try:
        client = _client(failing)
        _until(failing, lambda f: failing.runner.source_status()["tracker"]["done"] and not f.pose.ok)
        st = client.get("/api/state").json()
        assert st["sources"]["tracker"]["status"] == "error"
        assert "connection lost" in st["sources"]["tracker"]["error"] and st["status"] in ("STALE", "MISSING")
    finally:
        failing.close()


def test_feature_serve_flags_open_the_devices_of_ar_run(recorded):
    """`endoar serve --video --tracker --camera --handeye --registration` builds its session with `ar run`'s
    own parser (`cli.ar.open_devices`): here a video file and a tracking recording (pose_source "replay")."""
    from endoar.cli.serve import _device_session

    d, *_ = recorded
    session = _device_session(str(d / "scope.avi"), str(d / "tracking.mcap"), d / "camera.json", d / "handeye.txt",
                              d / "registration.txt", tool=TOOL, latency_ms=0.0, camera_latency_ms=0.0,
                              depth="none", undistort=False, plan=None, fps=8.0, image_format="jpeg")
    try:
        f = _until(session, lambda f: f is not None)
        st = session.state(f)
        assert st["pose_source"] == "replay" and st["depth_source"] == "none"
        assert "no depth" in st["depth_label"] and f.ar.depth_mm is None
        assert st["calibration"]["source"] == "given (files)" and st["calibration"]["camera"].endswith("camera.json")
        assert st["sources"]["tracker"]["given"].endswith("tracking.mcap")
        json.dumps(st)
    finally:
        session.close()


def test_exception_serve_bad_device_input(recorded, capsys, tmp_path):
    from endoar.cli.entry_points import main

    d, *_ = recorded
    files = ["--camera", str(d / "camera.json"), "--handeye", str(d / "handeye.txt"),
             "--registration", str(d / "registration.txt")]
    cases = [
        (["--video", str(tmp_path / "missing.avi"), "--tracker", str(d / "tracking.mcap"), *files, "--depth", "none"],
         "--video"),
        (["--video", str(d / "scope.avi"), "--tracker", str(tmp_path / "none.mcap"), *files, "--depth", "none"],
         "--tracker"),
        (["--video", str(d / "scope.avi")], "serving devices needs"),
        (["--video", str(d / "scope.avi"), "--tracker", str(d / "tracking.mcap"), *files, "--depth", "oracle"],
         "--depth"),
    ]
    for args, expected in cases:
        assert main(["serve", "--port", "0", *args]) == 2, args
        _, err = capsys.readouterr()
        lines = [ln for ln in err.strip().splitlines() if not ln.startswith("endoar serve: opening")]
        assert len(lines) == 1 and expected in lines[0] and "Traceback" not in err, err
