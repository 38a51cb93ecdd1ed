"""Runner: latest-value semantics (drops counted), caught stage errors, async stage, latency statistics."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from endoar.geometry.camera import CameraModel
from endoar.geometry.transforms import make_transform
from endoar.streams.records import ToolPose, TrackingSample, VideoFrame
from endoar.pipeline.runner import (
    AsyncResult,
    AsyncStage,
    LatencyStats,
    LiveFrame,
    Runner,
    Stage,
    pose_stage,
    undistort_stage,
)
from endoar.pipeline.sync import PoseBuffer, SyncStatus

MS = 1_000_000


class ListSource:
    """A Source over a list, optionally pacing items (`period_s`)."""

    def __init__(self, items, period_s: float = 0.0):
        self.items = list(items)
        self.period_s = period_s
        self.entered = self.exited = 0

    def __enter__(self):
        self.entered += 1
        return self

    def __exit__(self, *exc):
        self.exited += 1

    def __iter__(self):
        for item in self.items:
            if self.period_s:
                time.sleep(self.period_s)
            yield item


def _frames(n: int, t0_ns: int = 0, period_ns: int = 20 * MS, shape=(8, 8, 3)):
    return [VideoFrame(t0_ns + k * period_ns, k, np.full(shape, k % 256, np.uint8)) for k in range(n)]


class ListSink:
    def __init__(self):
        self.frames: list[LiveFrame] = []

    def write(self, frame):
        self.frames.append(frame)


# ---------------------------------------------------------------------- latency statistics
def test_feature_latency_stats_percentiles_exact():
    st = LatencyStats(window=100)
    for v in range(1, 101):
        st.record(v)
    s = st.summary()
    assert s["p50_ms"] == pytest.approx(50.5) and s["p95_ms"] == pytest.approx(95.05)
    assert s["mean_ms"] == pytest.approx(50.5) and s["max_ms"] == 100.0 and s["n"] == 100
    for v in range(101, 201):  # the window keeps 101..200
        st.record(v)
    s = st.summary()
    assert s["count"] == 200 and s["n"] == 100
    assert s["p50_ms"] == pytest.approx(150.5) and s["p95_ms"] == pytest.approx(195.05)
    assert LatencyStats().summary()["p50_ms"] is None
    with pytest.raises(ValueError, match="window"):
        LatencyStats(0)


# ---------------------------------------------------------------------- synchronous path
def test_feature_run_once_stages_in_order_with_timing():
    seen = []

    def a(frame):
        seen.append("a")
        return frame.with_data(a=frame.frame_number * 2)

    def b(frame):
        seen.append("b")
        return frame.with_data(b=frame.data["a"] + 1)

    sink = ListSink()
    r = Runner(stages=[a, Stage("b", b)], sinks=[sink], clock=lambda: 50 * MS)
    out = r.run_once(VideoFrame(10 * MS, 3, np.zeros((2, 2, 3), np.uint8)))
    assert seen == ["a", "b"] and out.data["a"] == 6 and out.data["b"] == 7
    assert set(out.stage_ms) == {"a", "b"} and out.ok
    assert sink.frames == [out]
    st = r.stats()
    assert st.frames_processed == 1 and st.stages["a"]["calls"] == 1
    assert st.capture_to_output["p50_ms"] == pytest.approx(40.0)  # injected clock: 50 ms - 10 ms


def test_feature_raising_stage_is_caught_counted_and_flagged():
    def boom(frame):
        if frame.frame_number % 2:
            raise RuntimeError("bad frame")
        return frame.with_data(boom="ok")

    r = Runner(stages=[Stage("boom", boom), Stage("after", lambda f: f.with_data(after=True))])
    outs = [r.run_once(f) for f in _frames(6)]
    assert [o.ok for o in outs] == [True, False] * 3
    assert outs[1].errors == ("boom: RuntimeError: bad frame",)
    assert all(o.data["after"] for o in outs)  # later stages still ran
    assert r.stats().stages["boom"]["errors"] == 3


def test_feature_sync_stage_latency_compensated_camera_pose():
    buf = PoseBuffer("scope")
    sensor_from_camera = make_transform(np.eye(3), [0.0, 0.0, 2.0])
    r = Runner(stages=[pose_stage(buf, tool_from_output=sensor_from_camera, latency_ns=80 * MS)], buffers=[buf])
    for k in range(10):  # measured at k*25 ms, stamped 80 ms later; x = t in mm/ms
        r.feed(TrackingSample(k * 25 * MS + 80 * MS, k, {"scope": ToolPose(make_transform(np.eye(3), [k * 25.0, 0, 0]))}))
    out = r.run_once(VideoFrame(110 * MS, 0, np.zeros((2, 2, 3), np.uint8)))
    cam = out.poses["camera"]
    assert cam.ok and cam.tool == "camera"
    np.testing.assert_allclose(cam.world_from_tool[:3, 3], [110.0, 0.0, 2.0], atol=1e-9)
    late = r.run_once(VideoFrame(2000 * MS, 1, np.zeros((2, 2, 3), np.uint8)))
    assert late.poses["camera"].status is SyncStatus.STALE


def test_feature_undistort_stage_keeps_raw():
    cam = CameraModel.from_fov(90.0, (32, 24), dist=(-0.2, 0.05, 0, 0, 0))
    img = np.random.default_rng(0).integers(0, 255, (24, 32, 3), dtype=np.uint8)
    out = Runner(stages=[undistort_stage(cam)]).run_once(VideoFrame(0, 0, img))
    np.testing.assert_array_equal(out.image, cam.undistort_image(img))
    assert out.data["raw_image"] is img


def test_feature_async_stage_inline_when_not_started():
    st = AsyncStage(lambda f: f.frame_number * 10, name="depth")
    out = Runner(stages=[st]).run_once(VideoFrame(5 * MS, 4, np.zeros((2, 2, 3), np.uint8)))
    res = out.data["depth"]
    assert isinstance(res, AsyncResult) and res.value == 40 and res.source_t_ns == 5 * MS
    assert res.source_frame_number == 4 and res.age_ms(25 * MS) == pytest.approx(20.0)


# ---------------------------------------------------------------------- threaded mode
def test_feature_latest_value_slow_stage_sees_only_newest_and_drops_are_counted():
    n = 60
    seen: list[int] = []

    def slow(frame):
        seen.append(frame.frame_number)
        time.sleep(0.03)
        return frame

    sink = ListSink()
    src = ListSource(_frames(n), period_s=0.002)
    r = Runner(sources=[src], stages=[Stage("slow", slow)], sinks=[sink], log_every_s=0)
    st = r.run(timeout=20)
    assert src.entered == 1 and src.exited == 1
    assert st.frames_in == n
    assert st.frames_processed == len(seen) < n // 3  # 2 ms frames vs a 30 ms stage
    assert st.frames_processed + st.frames_dropped == n  # every frame is processed or counted as dropped
    assert seen == sorted(seen) and seen[-1] == n - 1  # in order, and the newest one always gets done
    assert sum(f.dropped_before for f in sink.frames) <= st.frames_dropped
    assert sink.frames[-1].frame_number == n - 1
    assert st.stages["slow"]["p50_ms"] >= 29.0


def test_feature_raising_stage_does_not_stop_the_threaded_runner():
    seen: list[int] = []

    def flaky(frame):
        seen.append(frame.frame_number)
        if frame.frame_number % 3 == 0:
            raise ValueError(f"frame {frame.frame_number}")
        return frame

    sink = ListSink()
    n = 30
    r = Runner(sources=[ListSource(_frames(n), period_s=0.003)], stages=[Stage("flaky", flaky)], sinks=[sink],
               log_every_s=0)
    st = r.run(timeout=20)
    assert st.stages["flaky"]["calls"] == st.frames_processed == len(seen)
    assert st.stages["flaky"]["errors"] == sum(1 for k in seen if k % 3 == 0) >= 3
    assert sink.frames[-1].frame_number == n - 1  # it kept running to the end
    for f in sink.frames:
        assert bool(f.errors) == (f.frame_number % 3 == 0)
        assert f.errors == () or f.errors == (f"flaky: ValueError: frame {f.frame_number}",)


def test_feature_async_stage_runs_on_latest_input_and_keeps_frame_time():
    gate = threading.Event()
    computed: list[int] = []

    def depth(frame):
        gate.wait(2.0)
        computed.append(frame.frame_number)
        return float(frame.frame_number)

    st = AsyncStage(depth, name="depth")
    st.start()
    try:
        frames = [LiveFrame.from_video(f) for f in _frames(10)]
        first = st(frames[0])
        assert first.data["depth"] is None  # nothing finished yet: never blocks the chain
        time.sleep(0.02)  # worker has taken frame 0 and waits on the gate
        for f in frames[1:]:
            st(f)  # frames 1..9 overwrite each other in the worker's slot
        gate.set()
        assert st.wait_idle(5.0)
        out = st(frames[9].replace(t_ns=10**9))
        res = out.data["depth"]
        assert computed[0] == 0 and computed[-1] == 9 and len(computed) <= 3
        c = st.counters()
        assert c["computed"] + c["dropped"] + c["errors"] >= 10
        assert c["dropped"] >= 7
        # the result carries the time of the frame it was computed from, not the current one
        assert res.value == 9.0 and res.source_frame_number == 9
        assert res.source_t_ns == frames[9].t_ns != out.t_ns
    finally:
        st.stop()


def test_feature_async_stage_errors_are_counted_and_flagged():
    st = AsyncStage(lambda f: 1 / 0, name="depth")
    out = st(LiveFrame.from_video(_frames(1)[0]))
    assert out.errors and out.errors[0].startswith("depth: ZeroDivisionError")
    assert st.counters()["errors"] == 1 and out.data["depth"] is None
    r = Runner(stages=[st])
    r.run_once(_frames(1)[0])
    assert r.stats().stages["depth"]["errors"] == 2


def test_feature_threaded_pipeline_with_tracker_and_depth():
    """Video + tracker sources, sync with latency compensation, async depth: poses OK and exact."""
    n = 40
    lat = 30 * MS
    video = _frames(n, t0_ns=100 * MS, period_ns=20 * MS)
    tracking = [TrackingSample(k * 10 * MS + lat, k, {"scope": ToolPose(make_transform(np.eye(3), [k * 10.0, 0, 0]))})
                for k in range(n * 2 + 20)]
    buf = PoseBuffer("scope", capacity=512)
    depth = AsyncStage(lambda f: np.full((8, 8), float(f.frame_number), np.float32), name="depth")
    sink = ListSink()
    r = Runner(sources={"em": ListSource(tracking), "video": ListSource(video, period_s=0.004)},
               stages=[pose_stage(buf, latency_ns=lat, wait_ms=200.0), depth], sinks=[sink], buffers=[buf],
               log_every_s=0)
    st = r.run(timeout=20)
    assert st.tracking_samples == len(tracking) and st.sources["em"]["done"] and st.sources["video"]["done"]
    assert len(sink.frames) >= 5
    for f in sink.frames:
        cam = f.poses["camera"]
        assert cam.ok
        np.testing.assert_allclose(cam.world_from_tool[0, 3], f.t_ns / MS, atol=1e-6)  # x(t) = t in mm/ms
        res = f.data["depth"]
        if res is not None:
            assert res.source_t_ns <= f.t_ns
    d = st.to_dict()
    assert set(d["stages"]) == {"sync:camera", "depth"}
    assert d["stages"]["depth"]["async"]["submitted"] == st.frames_processed


def test_exception_bad_stages():
    with pytest.raises(TypeError, match="stages"):
        Runner(stages=[42])
    with pytest.raises(ValueError, match="unique"):
        Runner(stages=[Stage("a", lambda f: f), Stage("a", lambda f: f)])


def test_feature_errors_logged_rate_limited(caplog):
    r = Runner(stages=[Stage("boom", lambda f: 1 / 0)])
    with caplog.at_level("WARNING", logger="endoar.pipeline.runner"):
        for f in _frames(50):
            r.run_once(f)
    records = [rec for rec in caplog.records if "boom" in rec.getMessage()]
    assert len(records) == 1 and records[0].exc_info is not None  # first one with its traceback
    assert r.stats().stages["boom"]["errors"] == 50


def test_feature_feed_without_sources_keeps_running_and_routes_items():
    sink = ListSink()
    r = Runner(stages=[Stage("id", lambda f: f)], sinks=[sink], log_every_s=0)
    with r:
        time.sleep(0.05)
        assert r.running
        r.feed(_frames(1)[0])
        r.feed({"fbg": 1}, source="fbg")
        deadline = time.monotonic() + 5
        while not sink.frames and time.monotonic() < deadline:
            time.sleep(0.005)
    assert len(sink.frames) == 1 and r.slots["fbg"].get()[0] == {"fbg": 1}


class _LiveStream:
    """A real-time Source: `n` items `period_s` apart, each built from the host clock when it is emitted."""

    def __init__(self, n: int, period_s: float, make):
        self.n, self.period_s, self.make = n, period_s, make

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        pass

    def __iter__(self):
        from endoar.streams.records import now_ns

        start = time.monotonic()
        for k in range(self.n):
            time.sleep(max(0.0, start + k * self.period_s - time.monotonic()))
            yield self.make(k, now_ns())


def _slow_tracker_run(delay_line: bool):
    """Video at 50 Hz stamped at acquisition; a tracker at 100 Hz whose samples arrive 80 ms after the pose they
    measured (x = acquisition time in ms). Returns (frames emitted, sink frames)."""
    lat = 80 * MS
    n_video = 50
    video = _LiveStream(n_video, 0.02, lambda k, t: VideoFrame(t, k, np.zeros((4, 4, 3), np.uint8)))
    tracker = _LiveStream(int(n_video * 2 + 20), 0.01, lambda k, t: TrackingSample(
        t, k, {"scope": ToolPose(make_transform(np.eye(3), [(t - lat) / MS, 0.0, 0.0]))}))
    buf = PoseBuffer("scope", capacity=512)
    sink = ListSink()
    if delay_line:
        r = Runner(sources={"em": tracker, "video": video}, stages=[pose_stage(buf, latency_ns=lat)], sinks=[sink],
                   buffers=[buf], log_every_s=0, frame_history=16,
                   frame_ready=lambda f: (buf.latest_t_ns() or -1) >= f.t_ns + lat)
    else:  # the sync waits on the pipeline thread for the bracketing sample
        r = Runner(sources={"em": tracker, "video": video}, stages=[pose_stage(buf, latency_ns=lat, wait_ms=150.0)],
                   sinks=[sink], buffers=[buf], log_every_s=0)
    r.run(timeout=30)
    return n_video, sink.frames


def test_feature_delay_line_keeps_video_throughput_with_a_slow_tracker():
    n, waited = _slow_tracker_run(delay_line=False)
    n, delayed = _slow_tracker_run(delay_line=True)
    # waiting ~80 ms per frame on the pipeline thread processes about one frame in four; the delay line
    # processes the newest frame whose pose has arrived, so nearly every frame
    assert len(delayed) >= 0.5 * n and len(delayed) > 1.5 * len(waited)
    ok = [f for f in delayed if f.poses["camera"].ok]
    assert len(ok) >= 0.5 * n
    for f in ok:  # interpolated between bracketing samples, not extrapolated: exact for linear motion
        np.testing.assert_allclose(f.poses["camera"].world_from_tool[0, 3], f.t_ns / MS, atol=1e-3)


def test_exception_delay_line_history():
    with pytest.raises(ValueError, match="frame_history"):
        Runner(frame_ready=lambda f: True, frame_history=0)
