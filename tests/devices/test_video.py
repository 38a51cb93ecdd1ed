"""Video Sources: OpenCV capture of a file written here (count, order, pacing, EOF, stamps), bad devices,
live-device retry, and the simulated endoscope's stamps on the EM tracker's clock."""

from __future__ import annotations

import threading
import time

import cv2
import numpy as np
import pytest

from endoar.devices.source import Source
from endoar.devices.video import SimulatedEndoscopeSource, VideoCaptureSource
from endoar.errors import DeviceError
from endoar.streams.records import VideoFrame

N, W, H, FPS = 12, 64, 48, 25.0


def _frame(k: int) -> np.ndarray:
    """A frame whose mean level encodes k (robust to MJPG) plus a colour pattern (RGB order)."""
    img = np.zeros((H, W, 3), np.uint8)
    img[:, :, 0] = 20 + 15 * k  # red channel carries the index
    img[:, :, 1] = 200
    img[: H // 2, :, 2] = 255  # blue in the top half
    return img


@pytest.fixture(scope="module")
def avi(tmp_path_factory):
    path = tmp_path_factory.mktemp("video") / "known.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (W, H))
    assert writer.isOpened()
    for k in range(N):
        writer.write(cv2.cvtColor(_frame(k), cv2.COLOR_RGB2BGR))
    writer.release()
    return path


def _read_all(src) -> list[VideoFrame]:
    with src:
        return list(src)


def test_smoke_protocol(avi):
    src = VideoCaptureSource(avi)
    assert isinstance(src, Source)
    assert src.kind == "file" and not src.is_live


def test_feature_file_count_order_colour_and_eof(avi):
    src = VideoCaptureSource(avi)
    frames = _read_all(src)
    assert len(frames) == N and src.frames == N and src.dropped == 0
    assert src.status in ("ended", "closed") and src.frame_size == (W, H) and src.fps == pytest.approx(FPS)
    assert [f.frame_number for f in frames] == list(range(N))
    for k, f in enumerate(frames):
        assert f.image.dtype == np.uint8 and f.image.shape == (H, W, 3)
        assert abs(float(f.image[:, :, 0].mean()) - (20 + 15 * k)) < 3.0  # RGB order, this frame's index
        assert f.image[: H // 2, :, 2].mean() > 240 and f.image[H // 2:, :, 2].mean() < 15
    t = np.array([f.t_ns for f in frames])
    assert np.all(np.diff(t) > 0)
    # as fast as possible: 12 frames take far less than their 0.48 s of playback
    assert (t[-1] - t[0]) / 1e9 < 0.3
    np.testing.assert_allclose([f.device_time_s for f in frames], np.arange(N) / FPS, atol=1e-6)


def test_feature_realtime_paces_to_fps(avi):
    frames = _read_all(VideoCaptureSource(avi, realtime=True))
    t = np.array([f.t_ns for f in frames]) / 1e9
    assert len(frames) == N
    assert t[-1] - t[0] == pytest.approx((N - 1) / FPS, abs=0.03)  # 0.44 s
    assert np.all(np.diff(t) > 0.5 / FPS)


def test_feature_realtime_skips_frames_when_the_reader_is_late(avi):
    src = VideoCaptureSource(avi, realtime=True)
    got = []
    with src:
        for f in src:
            got.append(f.frame_number)
            if f.frame_number == 2:
                time.sleep(4.5 / FPS)  # 180 ms: 4.5 frame periods behind
    assert src.dropped >= 3 and len(got) + src.dropped == N
    assert got[:3] == [0, 1, 2] and got[3] >= 6 and got == sorted(got)


def test_feature_file_timestamps_and_latency(avi):
    frames = _read_all(VideoCaptureSource(avi, timestamps="file", t0_ns=1_000))
    assert [f.t_ns for f in frames] == [1_000 + int(round(k * 1e9 / FPS)) for k in range(N)]
    lat = VideoCaptureSource(avi, camera_latency_s=0.5, max_frames=3)
    before = time.monotonic_ns()
    frames = _read_all(lat)
    assert len(frames) == 3 and lat.status in ("ended", "closed")
    assert all(f.t_ns < before - 0.4e9 for f in frames)  # acquisition = arrival - 500 ms


def test_exception_missing_and_unreadable_files(tmp_path):
    missing = tmp_path / "nope.avi"
    with pytest.raises(DeviceError, match="nope.avi"):
        with VideoCaptureSource(missing):
            pass
    junk = tmp_path / "junk.avi"
    junk.write_bytes(b"not a video at all" * 10)
    with pytest.raises(DeviceError, match="junk.avi"):
        VideoCaptureSource(junk).open()
    with pytest.raises(DeviceError, match="open it first"):
        list(VideoCaptureSource(junk))


@pytest.mark.parametrize("kwargs, match", [
    ({"device": 1.5}, "device"), ({"device": -1}, "device"), ({"device": ""}, "device"),
    ({"device": "x.avi", "fps": 0}, "fps"), ({"device": "x.avi", "camera_latency_s": -0.1}, "camera_latency_s"),
    ({"device": 0, "timestamps": "file"}, "timestamps"), ({"device": "x.avi", "timestamps": "gps"}, "timestamps"),
    ({"device": "x.avi", "backoff_s": (1.0, 0.5)}, "backoff_s"), ({"device": "x.avi", "size": (0, 10)}, "size"),
])
def test_exception_bad_config(kwargs, match):
    with pytest.raises(DeviceError, match=match):
        VideoCaptureSource(**kwargs)


def test_cardinality_device_kinds():
    assert VideoCaptureSource(0).kind == "camera" and VideoCaptureSource("2").target == 2
    assert VideoCaptureSource("rtsp://10.0.0.2/scope").kind == "url"
    assert VideoCaptureSource("a/b.mp4").kind == "file"


class _FlakyCapture:
    """Stands in for cv2.VideoCapture of a live device: delivers, stops for a while, delivers again."""

    def __init__(self, fail_from: int, fail_n: int) -> None:
        self.k = 0
        self.fail_from, self.fail_n = fail_from, fail_n
        self.released = False

    def isOpened(self):
        return True

    def grab(self):
        self.k += 1
        return not (self.fail_from <= self.k < self.fail_from + self.fail_n)

    def retrieve(self):
        return True, np.full((8, 8, 3), self.k % 256, np.uint8)

    def get(self, prop):
        return {cv2.CAP_PROP_FRAME_WIDTH: 8, cv2.CAP_PROP_FRAME_HEIGHT: 8}.get(prop, 0.0)

    def set(self, prop, value):
        return True

    def release(self):
        self.released = True


def test_feature_live_device_retries_with_backoff_and_recovers(monkeypatch):
    made = []

    def fake(self):
        made.append(_FlakyCapture(fail_from=3, fail_n=5 if not made else 0))
        return made[-1]

    monkeypatch.setattr(VideoCaptureSource, "_make_capture", fake)
    src = VideoCaptureSource(0, backoff_s=(0.001, 0.004), reopen_after=3)
    statuses = []
    with src:
        frames = []
        for f in src:
            frames.append(f)
            statuses.append(src.status)
            if len(frames) == 6:
                break
    assert len(frames) == 6 and src.read_failures == 3 and src.reopens == 1 and len(made) == 2
    assert "failed grab" in src.last_error and statuses[-1] == "streaming"
    assert made[0].released and made[1].released  # closed on exit


def test_feature_live_device_gives_up_and_close_ends_iteration(monkeypatch):
    monkeypatch.setattr(VideoCaptureSource, "_make_capture", lambda self: _FlakyCapture(fail_from=1, fail_n=10**9))
    src = VideoCaptureSource(0, backoff_s=(0.005, 0.01), give_up_after_s=0.1)
    t0 = time.monotonic()
    assert _read_all(src) == [] and src.status in ("failed",) and "no frame for" in src.last_error
    assert 0.09 < time.monotonic() - t0 < 1.0
    # without give-up, close() from another thread ends the iteration
    src = VideoCaptureSource(0, backoff_s=(0.005, 0.01))
    threading.Timer(0.1, src.close).start()
    t0 = time.monotonic()
    assert _read_all(src) == [] and time.monotonic() - t0 < 1.0


# ---------------------------------------------------------------------- simulated endoscope
class _FakeScene:
    """Renders the frame index into the image (no ray casting: the timing convention is what is tested)."""

    def render(self, world_from_camera, frame_index=0, styles=("endoscopic",)):
        from types import SimpleNamespace

        img = np.full((4, 4, 3), frame_index % 256, np.uint8)
        return SimpleNamespace(rgb={s: img for s in styles}, world_from_camera=np.asarray(world_from_camera))


@pytest.fixture(scope="module")
def traj():
    from endoar.geometry.transforms import make_transform
    from endoar.twin.trajectories import Trajectory

    times = 0.5 + np.arange(11) * 0.02
    poses = np.stack([make_transform(np.eye(3), [0.0, 0.0, 3.0 * t]) for t in times])
    return Trajectory(times, poses)


def test_feature_simulated_stamps_are_the_trajectory_times(traj):
    from endoar.devices.em import SimulatedEMTracker

    src = SimulatedEndoscopeSource(_FakeScene(), traj, t0_ns=0)
    assert isinstance(src, Source) and len(src) == 11
    frames = _read_all(src)
    assert [f.t_ns for f in frames] == [int(round((t - 0.5) * 1e9)) for t in traj.times_s]
    assert [f.frame_number for f in frames] == list(range(11)) and frames[4].image[0, 0, 0] == 4
    np.testing.assert_allclose([f.device_time_s for f in frames], traj.times_s - 0.5, atol=1e-12)
    # at a common rate, frame k and EM sample k are measured at the same instant: the EM stamp is
    # that instant + the tracker latency on the same clock
    em = SimulatedEMTracker(traj, rate_hz=50.0, latency_s=0.08, noise=None, t0_ns=0)
    video = SimulatedEndoscopeSource(_FakeScene(), traj, rate_hz=50.0, t0_ns=0)
    np.testing.assert_allclose(video.times_s, em.measurement_times_s, atol=1e-12)
    with em, video:
        pairs = list(zip(video, em))
    assert len(pairs) == 11
    for f, s in pairs:
        assert s.t_ns - f.t_ns == 80_000_000 and s.device_time_s == pytest.approx(f.device_time_s)
    np.testing.assert_allclose(video.world_from_camera, traj.at(video.times_s), atol=1e-12)


def test_feature_simulated_realtime(traj):
    src = SimulatedEndoscopeSource(_FakeScene(), traj, realtime=True)
    before = time.monotonic_ns()
    frames = _read_all(src)
    after = time.monotonic_ns()
    assert len(frames) == 11 and src.t0_ns >= before
    assert (after - before) / 1e9 == pytest.approx(0.2, abs=0.05)  # paced: 10 intervals of 20 ms
    assert [f.t_ns - src.t0_ns for f in frames] == [int(round(k * 0.02 * 1e9)) for k in range(11)]


def test_exception_simulated_bad_args(traj):
    with pytest.raises(DeviceError, match="style"):
        SimulatedEndoscopeSource(_FakeScene(), traj, style="sepia")
    with pytest.raises(DeviceError, match="scene"):
        SimulatedEndoscopeSource(object(), traj)
    with pytest.raises(DeviceError, match="trajectory"):
        SimulatedEndoscopeSource(_FakeScene(), np.eye(4))
    with pytest.raises(DeviceError, match="rate_hz"):
        SimulatedEndoscopeSource(_FakeScene(), traj, rate_hz=0)
    with pytest.raises(DeviceError, match="duration_s"):
        SimulatedEndoscopeSource(_FakeScene(), traj, duration_s=5.0)
