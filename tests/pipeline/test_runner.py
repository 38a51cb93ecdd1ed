"""Runner: latest-value semantics (drops counted), caught stage errors, the depth worker, the delay line, the
simulated clock (deterministic), latency models."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from endoar.geometry.camera import CameraModel
from endoar.geometry.transforms import make_transform
from endoar.pipeline.chain import ARPipeline
from endoar.pipeline.clock import LatencyModel, SimulatedClock
from endoar.pipeline.runner import Runner
from endoar.pipeline.stages import DepthStage
from endoar.streams.records import ToolPose, TrackingSample, VideoFrame, now_ns

MS = 1_000_000
SIZE = (16, 16)
CAM = CameraModel.from_fov(60.0, SIZE)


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


def _frames(n: int, t0_ns: int = 0, period_ns: int = 20 * MS):
    return [VideoFrame(t0_ns + k * period_ns, k, np.full((SIZE[1], SIZE[0], 3), k % 256, np.uint8)) for k in range(n)]


def _tracking(n: int, lat_ns: int = 0, period_ns: int = 10 * MS, tool: str = "scope"):
    """Samples measured at k * period (x = measurement time in ms), stamped `lat_ns` later (arrival)."""
    return [TrackingSample(k * period_ns + lat_ns, k, {tool: ToolPose(make_transform(np.eye(3), [k * period_ns / MS, 0, 0]))})
            for k in range(n)]


class _Report:
    message, nearest, nearest_mm = "ok", None, None

    class level:  # noqa: N801 - mimics GuidanceReport.level
        value = "OK"

    def to_dict(self):
        return {}


class _Monitor:
    """A guidance monitor that costs `sleep_s` per frame and raises on every `fail_every`-th call."""

    def __init__(self, sleep_s: float = 0.0, fail_every: int = 0):
        self.sleep_s, self.fail_every, self.calls = sleep_s, fail_every, []

    def evaluate_pose(self, pose, source=None):
        self.calls.append(pose.t_ns)
        if self.sleep_s:
            time.sleep(self.sleep_s)
        if self.fail_every and len(self.calls) % self.fail_every == 1:
            raise ValueError(f"call {len(self.calls)}")
        return _Report()


def _pipeline(**kw) -> ARPipeline:
    kw.setdefault("sensor_from_camera", np.eye(4))
    kw.setdefault("tool", "scope")
    return ARPipeline(CAM, **kw)


def test_feature_latest_value_slow_chain_sees_only_newest_and_drops_are_counted():
    n = 60
    monitor = _Monitor(sleep_s=0.03)
    sink = []
    src = ListSource(_frames(n), period_s=0.002)
    r = Runner(_pipeline(guidance=monitor), src, sinks=[sink.append], log_every_s=0)
    st = r.run(timeout=20)
    assert src.entered == 1 and src.exited == 1
    assert st["frames_in"] == n
    assert st["frames_processed"] == len(monitor.calls) < n // 3  # 2 ms frames vs a 30 ms stage
    assert st["frames_processed"] + st["frames_dropped"] == n  # processed or counted as dropped
    seen = [f.frame_number for f in sink]
    assert seen == sorted(seen) and seen[-1] == n - 1  # in order, and the newest one always gets done
    assert sum(f.dropped_before for f in sink) == st["frames_dropped"]
    assert st["latency"]["guidance"]["p50_ms"] >= 29.0


def test_feature_raising_stage_does_not_stop_the_threaded_runner(caplog):
    monitor = _Monitor(fail_every=3)
    sink = []
    n = 30
    r = Runner(_pipeline(guidance=monitor), ListSource(_frames(n), period_s=0.003), sinks=[sink.append],
               log_every_s=0)
    with caplog.at_level("WARNING", logger="endoar.pipeline.stages"):
        st = r.run(timeout=20)
    assert sink[-1].frame_number == n - 1  # it kept running to the end
    failed = [f for f in sink if f.errors]
    assert st["stage_errors"]["guidance"] == sum(1 for i in range(len(monitor.calls)) if i % 3 == 0) >= 3
    sunk = st["sinks"]["append"]
    assert sunk["written"] + sunk["dropped"] == st["frames_processed"]  # a sink may skip frames (latest value)
    assert 1 <= len(failed) <= st["stage_errors"]["guidance"]
    for f in failed:
        assert f.errors[0].startswith("guidance: ValueError: call") and f.guidance is None
        assert f.overlay.shape == f.image.shape  # the frame was still drawn
    assert len([rec for rec in caplog.records if "guidance" in rec.getMessage()]) == 1  # rate-limited


def test_feature_depth_worker_runs_on_latest_input_and_keeps_frame_time():
    gate = threading.Event()
    computed: list[int] = []

    def depth(image, k, truth):
        gate.wait(2.0)
        computed.append(k)
        return np.full((SIZE[1], SIZE[0]), float(k), np.float32)

    pipe = _pipeline(depth=DepthStage(depth, CAM))
    pipe.start()
    try:
        frames = _frames(10)
        first = pipe.process(frames[0], now_ns())
        assert first.depth_mm is None and first.depth_estimate is None  # nothing finished: never blocks
        time.sleep(0.02)  # the worker has taken frame 0 and waits on the gate
        for f in frames[1:]:
            pipe.process(f, now_ns())  # frames 1..9 overwrite each other in the worker's slot
        gate.set()
        assert pipe.depth.wait_idle(5.0)
        est, new = pipe.depth.latest(now_ns())
        assert new and computed[0] == 0 and computed[-1] == 9 and len(computed) <= 3
        c = pipe.depth.counters()
        assert c["computed"] + c["inputs_dropped"] + c["errors"] >= 10 and c["inputs_dropped"] >= 7
        # the result carries the time of the frame it was computed from
        assert float(est.raw_depth_mm[0, 0]) == 9.0 and est.frame_number == 9 and est.t_ns == frames[9].t_ns
        out = pipe.process(VideoFrame(10**9, 10, frames[9].image), now_ns())
        assert out.depth_t_ns is not None and out.depth_t_ns <= frames[9].t_ns < out.t_ns
        assert not out.depth_aligned  # no OK poses: an older depth cannot be warped into this frame
    finally:
        pipe.stop()


def test_feature_depth_errors_are_counted_and_the_chain_goes_on():
    pipe = _pipeline(depth=DepthStage(lambda image, k, truth: 1 / 0, CAM))
    out = pipe.process(_frames(1)[0], 0)
    assert out.depth_mm is None and pipe.depth.errors == 1
    assert pipe.depth.last_error.startswith("ZeroDivisionError")
    assert out.overlay.shape == out.image.shape


def test_feature_threaded_pipeline_with_tracker_and_depth():
    """Video + tracker sources, sync with latency compensation, depth worker: poses OK and exact."""
    n = 40
    lat = 30 * MS
    video = _frames(n, t0_ns=100 * MS, period_ns=20 * MS)
    tracking = _tracking(n * 2 + 20, lat)
    depth = DepthStage(lambda image, k, truth: np.full((SIZE[1], SIZE[0]), 5.0 + k, np.float32), CAM)
    sink = []
    pipe = _pipeline(depth=depth, latency_ns=lat, wait_ms=200.0)
    r = Runner(pipe, ListSource(video, period_s=0.004), ListSource(tracking), sinks=[sink.append], log_every_s=0)
    st = r.run(timeout=20)
    assert st["tracking_samples"] == len(tracking)
    assert st["sources"]["tracker"]["done"] and st["sources"]["video"]["done"]
    assert len(sink) >= 5 and st["not_ok_fraction"] == 0.0
    for f in sink:
        assert f.ok
        np.testing.assert_allclose(f.pose.world_from_tool[0, 3], f.t_ns / MS, atol=1e-6)  # x(t) = t in mm/ms
        if f.depth_estimate is not None:
            assert f.depth_estimate.t_ns <= f.t_ns and f.depth_aligned
    assert st["depth"]["computed"] >= 1


def test_exception_bad_arguments():
    with pytest.raises(TypeError, match="pipeline"):
        Runner(object())
    with pytest.raises(ValueError, match="frame_history"):
        Runner(_pipeline(), frame_ready=lambda f: True, frame_history=0)
    with pytest.raises(ValueError, match="lookup"):
        _pipeline(pose_lookup="magic")
    with pytest.raises(RuntimeError, match="simulated"):
        Runner(_pipeline(), ListSource([]), clock=SimulatedClock()).start()
    with pytest.raises(RuntimeError, match="simulated clock"):
        Runner(_pipeline(), ListSource([])).step()
    with pytest.raises(TypeError, match="feed"):
        Runner(_pipeline()).feed({"fbg": 1})


def test_feature_feed_without_sources_keeps_running():
    sink = []
    r = Runner(_pipeline(), sinks=[sink.append], log_every_s=0)
    with r:
        time.sleep(0.05)
        assert r.running
        r.feed(_frames(1)[0])
        deadline = time.monotonic() + 5
        while not sink and time.monotonic() < deadline:
            time.sleep(0.005)
    assert len(sink) == 1 and sink[0].pose.status.value == "MISSING"


class _LiveStream:
    """A real-time Source: `n` items `period_s` apart, each built from the host clock when it is emitted."""

    def __init__(self, n: int, period_s: float, make):
        self.n, self.period_s, self.make = n, period_s, make

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        pass

    def __iter__(self):
        start = time.monotonic()
        for k in range(self.n):
            time.sleep(max(0.0, start + k * self.period_s - time.monotonic()))
            yield self.make(k, now_ns())


def _slow_tracker_run(delay_line: bool):
    """Video at 50 Hz stamped at acquisition; a tracker at 100 Hz whose samples arrive 80 ms after the pose they
    measured (x = acquisition time in ms)."""
    lat = 80 * MS
    n_video = 50
    video = _LiveStream(n_video, 0.02, lambda k, t: VideoFrame(t, k, np.zeros((SIZE[1], SIZE[0], 3), np.uint8)))
    tracker = _LiveStream(int(n_video * 2 + 20), 0.01, lambda k, t: TrackingSample(
        t, k, {"scope": ToolPose(make_transform(np.eye(3), [(t - lat) / MS, 0.0, 0.0]))}))
    sink = []
    if delay_line:
        pipe = _pipeline(latency_ns=lat)
        r = Runner(pipe, video, tracker, sinks=[sink.append], log_every_s=0, frame_history=16,
                   frame_ready=lambda f: (pipe.buffer.latest_t_ns() or -1) >= f.t_ns + lat)
    else:  # the sync waits on the chain's thread for the bracketing sample
        r = Runner(_pipeline(latency_ns=lat, wait_ms=150.0), video, tracker, sinks=[sink.append], log_every_s=0)
    r.run(timeout=30)
    return n_video, sink


def test_feature_delay_line_keeps_video_throughput_with_a_slow_tracker():
    n, waited = _slow_tracker_run(delay_line=False)
    n, delayed = _slow_tracker_run(delay_line=True)
    # waiting ~80 ms per frame on the chain's thread processes about one frame in four; the delay line
    # processes the newest frame whose pose has arrived, so nearly every frame
    assert len(delayed) >= 0.5 * n and len(delayed) > 1.5 * len(waited)
    ok = [f for f in delayed if f.ok]
    assert len(ok) >= 0.5 * n
    for f in ok:  # interpolated between bracketing samples, not extrapolated: exact for linear motion
        np.testing.assert_allclose(f.pose.world_from_tool[0, 3], f.t_ns / MS, atol=1e-3)


# ---------------------------------------------------------------------- simulated clock
def _simulated(video_latency, depth_latency, lookup="capture", lat_ns=30 * MS):
    depth = DepthStage(lambda image, k, truth: np.full((SIZE[1], SIZE[0]), 5.0 + k, np.float32), CAM,
                       latency=depth_latency)
    pipe = _pipeline(depth=depth, latency_ns=lat_ns, pose_lookup=lookup)
    clock = SimulatedClock()
    depth.clock = clock
    return Runner(pipe, ListSource(_frames(30, t0_ns=200 * MS)), ListSource(_tracking(100, 30 * MS)), clock=clock,
                  video_latency=video_latency)


def test_feature_simulated_clock_is_deterministic_and_models_latency():
    runs = []
    for _ in range(2):
        r = _simulated(LatencyModel(0.1, 0.01, seed=3), LatencyModel(0.05, 0.005, seed=4))
        runs.append(r.run_frames())
    a, b = runs
    assert len(a) == 30
    for fa, fb in zip(a, b):  # same arrivals, same depth readiness, same poses: nothing depends on the machine
        assert fa.arrival_ns == fb.arrival_ns and fa.depth_t_ns == fb.depth_t_ns
        np.testing.assert_array_equal(fa.pose.world_from_tool, fb.pose.world_from_tool)
    arrivals = np.array([f.arrival_ns - f.t_ns for f in a]) / MS
    assert 60 < arrivals.min() and arrivals.max() < 140 and 5.0 < arrivals.std() < 15.0  # 100 +- 10 ms, jittered
    assert all(f.latency_label == "modelled" for f in a)
    new = [f for f in a if f.new_depth]
    c2d = np.array([f.depth_estimate.capture_to_depth_ms for f in new])
    assert len(new) >= 5 and np.all(c2d > 100 + 30)  # video latency + inference
    for f in a:  # the poses at capture, latency compensated: exact for linear motion
        if f.ok:
            np.testing.assert_allclose(f.pose.world_from_tool[0, 3], f.t_ns / MS, atol=1e-6)
    # the naive baseline holds the newest sample at arrival: it lags by latency + the video's latency
    naive = _simulated(LatencyModel(0.1), None, lookup="newest").run_frames()
    lag = np.array([f.t_ns / MS - f.pose.world_from_tool[0, 3] for f in naive if f.ok])
    assert len(lag) > 10 and np.all(lag < -60.0)  # the newest pose is of a later time than the capture


def test_feature_latency_model():
    m = LatencyModel(0.02, 0.01, min_s=0.005, seed=1)
    s = np.array([m.sample_s() for _ in range(2000)])
    assert s.min() >= 0.005 and abs(np.median(s) - 0.02) < 0.002 and 0.007 < s.std() < 0.011
    again = LatencyModel(0.02, 0.01, min_s=0.005, seed=1)
    assert [again.sample_ns() for _ in range(5)] == [int(round(x * 1e9)) for x in s[:5]]
    boot = LatencyModel.from_samples([10.0, 20.0, 30.0], seed=2)
    assert set(np.round([boot.sample_s() * 1e3 for _ in range(100)], 6)) <= {10.0, 20.0, 30.0}
    assert boot.label == "measured" and boot.describe()["n_samples"] == 3
    with pytest.raises(ValueError, match="mean_s"):
        LatencyModel(-1.0)
    with pytest.raises(ValueError, match="samples"):
        LatencyModel.from_samples([])
    clock = SimulatedClock(5)
    assert clock() == 5 and clock.set(3) == 5 and clock.advance(10) == 15
    with pytest.raises(ValueError):
        clock.advance(-1)
