"""`endoar ar run`: the real-device pipeline from a video file and an MCAP tracking recording of the twin
(both replayed in real time), the fused depth network, per-stage latency and the recording; bad input exits 2."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from endoar.cli.entry_points import main
from endoar.devices.em import DEFAULT_TRACKER_FROM_WORLD, EMToolSpec, SimulatedEMTracker
from endoar.devices.em import SensorCoils
from endoar.devices.video import SimulatedEndoscopeSource
from endoar.geometry.transforms import invert_transform
from endoar.io.mcap import McapRecorder

SIZE = (64, 64)
FPS = 25.0


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """Files of a recorded session: scope.avi, tracking.mcap, camera.json, handeye.txt, registration.txt."""
    from endoar.twin.scene import TwinScene
    from endoar.twin.trajectories import forward_backward

    d = tmp_path_factory.mktemp("arrun")
    with TwinScene.nasal(seed=0, image_size=SIZE) as scene:
        traj = forward_backward(scene.anatomy, speed_mm_s=3.0, rate_hz=FPS, amplitude_mm=1.8, cycles=1,
                                start_fraction=0.3)
        writer = cv2.VideoWriter(str(d / "scope.avi"), cv2.VideoWriter_fourcc(*"MJPG"), FPS, SIZE)
        n_frames = 0
        with SimulatedEndoscopeSource(scene, traj, t0_ns=0) as video:
            for frame in video:
                writer.write(cv2.cvtColor(frame.image, cv2.COLOR_RGB2BGR))
                n_frames += 1
        writer.release()
        tracker = SimulatedEMTracker(traj, tools={"Scope": EMToolSpec(SensorCoils.six_dof(),
                                                                      scene.endoscope.camera_from_sensor)},
                                     noise=None, t0_ns=10**9)
        with McapRecorder(d / "tracking.mcap") as rec, tracker:
            n_samples = 0
            for sample in tracker:
                rec.write_tracking(sample)
                n_samples += 1
        scene.camera.save_json(d / "camera.json")
        np.savetxt(d / "handeye.txt", scene.endoscope.sensor_from_camera)
        np.savetxt(d / "registration.txt", invert_transform(np.asarray(DEFAULT_TRACKER_FROM_WORLD)))
    return d, n_frames, n_samples


def _args(d, *extra):
    return ["ar", "run", "--video", str(d / "scope.avi"), "--tracker", str(d / "tracking.mcap"),
            "--camera", str(d / "camera.json"), "--handeye", str(d / "handeye.txt"),
            "--registration", str(d / "registration.txt"), *extra, "--json"]


def test_feature_ar_run_video_file_and_mcap_tracker(session, capsys, tmp_path):
    from endoar.pipeline.sinks import TOPIC_OVERLAY
    from endoar.io.mcap import read_depth, read_tracking, read_video

    d, n_frames, n_samples = session
    rec = tmp_path / "run.mcap"
    code = main(_args(d, "--tool", "Scope", "--record", str(rec)))
    out, err = capsys.readouterr()
    assert code == 0, err
    data = json.loads(out)  # exactly one JSON object
    lat = ", ".join(f"{k} {v['p50_ms']:.1f}/{v['p95_ms']:.1f} ms" for k, v in data["latency"].items()
                    if v["p50_ms"] is not None)
    print(f"ar run: {data['frames_processed']}/{data['frames_in']} frames, drops {data['drops']}, "
          f"not OK {data['not_ok_fraction']:.3f}; {lat}")
    assert data["frames_in"] == n_frames == 31
    assert 5 <= data["frames_processed"] <= n_frames
    assert data["frames_processed"] + data["frames_dropped"] == n_frames
    assert data["drops"]["pipeline"] == data["frames_dropped"] and data["drops"]["video"] >= 0
    assert data["not_ok_fraction"] < 0.3 and sum(data["status_counts"].values()) == data["frames_processed"]
    assert 0.5 * n_samples <= data["tracking_samples"] <= n_samples
    assert data["seconds"] == pytest.approx((n_frames - 1) / FPS, abs=1.0)  # paced: 1.2 s of video
    for stage in ("sync:camera", "depth", "warp", "annotations", "overlay", "capture_to_output"):
        lat = data["latency"][stage]
        assert lat["p50_ms"] is not None and lat["p95_ms"] >= lat["p50_ms"] >= 0.0
    assert all(n == 0 for n in data["stage_errors"].values())
    assert data["depth"] == "fused" and data["video"]["status"] in ("ended", "closed")
    # the recording: every tracker sample the pipeline saw, the displayed raw frames, overlays and depth
    assert len(read_tracking(rec)) == data["tracking_samples"]
    n_video = len(read_video(rec))
    assert 1 <= n_video <= data["frames_processed"] and len(read_video(rec, topic=TOPIC_OVERLAY)) == n_video
    frames = read_video(rec)
    assert frames[0].image.shape == (SIZE[1], SIZE[0], 3)
    depths = read_depth(rec)
    if data["latency"]["depth_compute"]["p50_ms"] is not None and depths:
        assert depths[0].depth_mm.shape == (SIZE[1], SIZE[0]) and np.isfinite(depths[0].depth_mm).mean() > 0.5


def test_exception_ar_run_bad_input(session, capsys, tmp_path):
    d, _, _ = session
    (tmp_path / "skew.txt").write_text("1 0 0 0\n0 2 0 0\n0 0 1 0\n0 0 0 1\n")
    wrong = json.loads((d / "camera.json").read_text())
    wrong["image_size"] = [128, 128]
    (tmp_path / "cam128.json").write_text(json.dumps(wrong))
    (tmp_path / "exists.mcap").write_bytes(b"")
    cases = {
        "--video": ["--video", str(tmp_path / "missing.avi")],
        "--tracker": ["--tracker", "tcp://host:1"],
        "recording": ["--tracker", str(tmp_path / "none.mcap")],
        "--handeye": ["--handeye", str(tmp_path / "skew.txt")],
        "--registration": ["--registration", str(tmp_path / "nope.txt")],
        "calibrated for": ["--camera", str(tmp_path / "cam128.json")],
        "--camera": ["--camera", str(tmp_path / "none.json")],
        "--record": ["--record", str(tmp_path / "exists.mcap")],
        "--duration": ["--duration", "-1"],
        "--latency-ms": ["--latency-ms", "-5"],
    }
    for expected, override in cases.items():
        argv = _args(d)
        for flag, value in zip(override[::2], override[1::2]):
            if flag in argv:
                argv[argv.index(flag) + 1] = value
            else:
                argv[-1:-1] = [flag, value]
        code = main(argv)
        out, err = capsys.readouterr()
        assert code == 2, (expected, err)
        assert out == "" and len(err.strip().splitlines()) == 1 and expected in err and "Traceback" not in err


def test_cardinality_tracker_specs(tmp_path):
    from endoar.cli.ar import _tracker_source
    from endoar.cli.common import UserError
    from endoar.devices.igtl import IGTLTrackerSource

    src = _tracker_source("igtl://10.1.2.3:18950", "Scope")
    assert isinstance(src, IGTLTrackerSource) and src.receiver.host == "10.1.2.3" and src.receiver.port == 18950
    assert src.tools == ["Scope"]  # device ScopeToTracker
    assert _tracker_source("igtl://localhost", "Scope").receiver.port == 18944  # OpenIGTLink's default port
    for bad in ("igtl://:99", "session.tum", "igtl://h:notaport"):
        with pytest.raises(UserError, match="--tracker"):
            _tracker_source(bad, "Scope")


def test_feature_ar_run_on_a_plan_views_and_review_for_slicer(session, capsys, tmp_path, phantom_plan_dir):
    """The recorded twin session (world = the phantom's model frame = the exported plan's LPS) on its plan:
    structures drawn, tri-planar views through the tracked tip, review folder with the registration."""
    from endoar.anatomy.plan import plan_anatomy, read_plan
    from endoar.io.markups import read_markups
    from endoar.io.text import read_itk_transform, read_matrix_file

    d, _, _ = session
    views, review = tmp_path / "views", tmp_path / "review"
    code = main(_args(d, "--depth", "none", "--plan", str(phantom_plan_dir), "--views", str(views),
                      "--review", str(review)))
    out, err = capsys.readouterr()
    assert code == 0, err
    data = json.loads(out)
    v, r = data["views"], data["review"]
    assert v["updates"] >= 1 and v["tip_outside_volume"] == 0 and (views / "navigation.png").is_file()
    anatomy = plan_anatomy(read_plan(phantom_plan_dir))
    assert anatomy.is_inside_lumen(np.array([v["last_tip_lps_mm"]]))[0]
    (tip,) = read_markups(review / "tip_path.mrk.json")
    assert len(tip) >= 3 and anatomy.is_inside_lumen(tip.points_lps_mm).all()  # noise-free tracker
    assert np.allclose(read_itk_transform(review / r["files"]["registration"]),
                       read_matrix_file(d / "registration.txt"), atol=1e-12)
    # --views without a plan: exit 2
    code = main(_args(d, "--depth", "none", "--views", str(tmp_path / "v2")))
    out, err = capsys.readouterr()
    assert code == 2 and "--views: needs --plan" in err
