"""The live pipeline runner (DESIGN.md section 5): sources -> stages -> sinks, joined by latest-value slots.

    buffer = PoseBuffer("scope")
    runner = Runner(
        sources=[video_source, em_tracker],            # Source protocol: context manager + iterator
        stages=[pose_stage(buffer, tool_from_output=sensor_from_camera, latency_ns=lat),
                undistort_stage(camera),
                AsyncStage(predict_depth, name="depth"),   # own rate, latest result + its frame time
                Stage("overlay", draw)],
        sinks=[ui, recorder],                          # `write(frame)` or plain callables
        buffers=[buffer],
    )
    with runner:                                       # start() ... stop()
        ...
    runner.stats().to_dict()                           # per-stage p50/p95 latency, drops, errors

Threads and clocks belong to the runner only (STYLE: Holoscan's compose). In threaded mode:

- one thread per source iterates it: a `VideoFrame` goes to the frame slot (a `LatestValue`, one
  value, never a queue), a `TrackingSample` into every `PoseBuffer` (each keeps its tool's history
  for interpolation) and the `tracking` slot, anything else to the slot named after the source;
- the pipeline thread takes the *newest* frame (frames that arrived meanwhile are dropped and
  counted), wraps it in a `LiveFrame` and runs the stages in order, timing each;
- an `AsyncStage` runs its function on its own worker thread on the newest input it was handed and
  returns at once with its latest result (`AsyncResult`, carrying the time of the frame it was
  computed from) - e.g. depth, slower than the video;
- each sink has its own thread and latest-value slot, so a slow sink never slows the pipeline.

A stage that raises is caught: the frame passes on unchanged by that stage with an entry in
`LiveFrame.errors`, the error is counted per stage and logged (rate-limited) - the live pipeline
keeps running. `run_once(frame)` runs the same stages synchronously (async stages inline) for tests
and offline replay.

Latency: `LatencyStats` per stage (wall time of the call) and end to end ("capture_to_output": the
runner clock at the end of the stages minus the frame's acquisition `t_ns`), p50/p95 over a bounded
window, logged every `log_every_s`.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import threading
import time
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from endoar.streams.latest import LatestValue
from endoar.streams.records import TrackingSample, VideoFrame, now_ns
from endoar.pipeline.sync import PoseBuffer, SyncedPose

__all__ = [
    "LatencyStats",
    "LiveFrame",
    "Stage",
    "AsyncStage",
    "AsyncResult",
    "Runner",
    "RunnerStats",
    "pose_stage",
    "undistort_stage",
]

logger = logging.getLogger(__name__)


# ---------------------------------------------------------------------- latency statistics
class LatencyStats:
    """Latency samples over a bounded window; percentiles on demand. Thread-safe.

    Args:
        window: most recent samples kept (>= 1).

    Percentiles are numpy's default (linear interpolation between order statistics).
    """

    def __init__(self, window: int = 1024) -> None:
        if int(window) != window or window < 1:
            raise ValueError(f"window: expected an integer >= 1, got {window!r}")
        self.window = int(window)
        self._values: collections.deque[float] = collections.deque(maxlen=self.window)
        self._count = 0
        self._lock = threading.Lock()

    def record(self, ms: float) -> None:
        """Add one latency, ms."""
        with self._lock:
            self._values.append(float(ms))
            self._count += 1

    @property
    def count(self) -> int:
        """Samples recorded so far (including those out of the window)."""
        return self._count

    def values(self) -> np.ndarray:
        """(n,) float64 copy of the window, oldest first, ms."""
        with self._lock:
            return np.array(self._values, dtype=np.float64)

    def percentile(self, q: float) -> float:
        """The q-th percentile (0-100) of the window, ms; NaN when empty."""
        v = self.values()
        return float(np.percentile(v, q)) if len(v) else float("nan")

    def summary(self) -> dict:
        """{"count", "n", "p50_ms", "p95_ms", "mean_ms", "max_ms"}: JSON-ready (None when empty)."""
        v = self.values()
        if len(v) == 0:
            return {"count": self._count, "n": 0, "p50_ms": None, "p95_ms": None, "mean_ms": None, "max_ms": None}
        p50, p95 = np.percentile(v, [50.0, 95.0])
        return {"count": self._count, "n": int(len(v)), "p50_ms": float(p50), "p95_ms": float(p95),
                "mean_ms": float(v.mean()), "max_ms": float(v.max())}


class _RateLimitedLog:
    """Log an error the first time, then at most once per `interval_s` with the number suppressed."""

    def __init__(self, interval_s: float = 5.0) -> None:
        self.interval_s = float(interval_s)
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = collections.defaultdict(int)
        self._lock = threading.Lock()

    def __call__(self, key: str, exc: BaseException) -> None:
        now = time.monotonic()
        with self._lock:
            last = self._last.get(key)
            if last is not None and now - last < self.interval_s:
                self._suppressed[key] += 1
                return
            n = self._suppressed.pop(key, 0)
            self._last[key] = now
        more = f" (+{n} more since last report)" if n else ""
        logger.warning("%s raised %s: %s%s", key, type(exc).__name__, exc, more,
                       exc_info=last is None)


# ---------------------------------------------------------------------- the frame record
def _ro(mapping: Mapping | None) -> Mapping:
    return MappingProxyType(dict(mapping or {}))


@dataclass(frozen=True, eq=False)
class LiveFrame:
    """One video frame on its way through the stages (frozen: a stage returns a new one).

    Attributes:
        t_ns: the frame's acquisition time, host monotonic ns.
        frame_number: the device's frame number.
        image: (h, w, 3) uint8 RGB (or (h, w)): the current image (raw, then undistorted, then drawn on).
        video: the source VideoFrame (None when built directly).
        poses: name -> SyncedPose at the frame time ("camera": world_from_camera), read-only.
        data: stage outputs by key (e.g. "depth": AsyncResult, "overlay": image), read-only.
        stage_ms: stage name -> wall time of its call, ms, read-only.
        errors: "<stage>: <Error>: <message>" for every stage that failed on this frame.
        dropped_before: frames the pipeline dropped (latest-value) since the previous processed one.
    """

    t_ns: int
    frame_number: int
    image: np.ndarray
    video: VideoFrame | None = None
    poses: Mapping[str, SyncedPose] = field(default_factory=dict)
    data: Mapping[str, Any] = field(default_factory=dict)
    stage_ms: Mapping[str, float] = field(default_factory=dict)
    errors: tuple[str, ...] = ()
    dropped_before: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "poses", _ro(self.poses))
        object.__setattr__(self, "data", _ro(self.data))
        object.__setattr__(self, "stage_ms", _ro(self.stage_ms))
        object.__setattr__(self, "errors", tuple(self.errors))

    @classmethod
    def from_video(cls, frame: VideoFrame, dropped_before: int = 0) -> "LiveFrame":
        return cls(t_ns=int(frame.t_ns), frame_number=int(frame.frame_number), image=frame.image, video=frame,
                   dropped_before=int(dropped_before))

    def replace(self, **changes) -> "LiveFrame":
        """A copy with fields changed (dataclasses.replace)."""
        return dataclasses.replace(self, **changes)

    def with_data(self, **items) -> "LiveFrame":
        """A copy with `data` entries added or replaced."""
        return dataclasses.replace(self, data={**self.data, **items})

    def with_pose(self, name: str, pose: SyncedPose) -> "LiveFrame":
        """A copy with `poses[name] = pose`."""
        return dataclasses.replace(self, poses={**self.poses, name: pose})

    @property
    def ok(self) -> bool:
        """No stage failed on this frame."""
        return not self.errors


# ---------------------------------------------------------------------- stages
class Stage:
    """A named processor: `LiveFrame -> LiveFrame`, pure or with its state explicit.

    Args:
        name: label in statistics, logs and `LiveFrame.errors`.
        fn: the processor.
    """

    def __init__(self, name: str, fn: Callable[[LiveFrame], LiveFrame]) -> None:
        if not callable(fn):
            raise TypeError(f"fn: expected a callable LiveFrame -> LiveFrame, got {type(fn).__name__}")
        self.name = str(name)
        self.fn = fn

    def __call__(self, frame: LiveFrame) -> LiveFrame:
        return self.fn(frame)

    def start(self) -> None:
        """Called by the runner before threaded operation (no-op)."""

    def stop(self, timeout: float = 2.0) -> None:
        """Called by the runner at stop (no-op)."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r})"


@dataclass(frozen=True, eq=False)
class AsyncResult:
    """The latest result of an `AsyncStage`, with the time of the frame it was computed from.

    Attributes:
        value: the function's return value (e.g. a (h, w) float32 depth map, mm).
        source_t_ns: acquisition time of the input frame, host monotonic ns.
        source_frame_number: its frame number.
        compute_ms: wall time of the computation, ms.
        done_t_ns: when it finished, host monotonic ns.
        seq: results produced so far by the stage (1 for the first).
    """

    value: Any
    source_t_ns: int
    source_frame_number: int
    compute_ms: float
    done_t_ns: int
    seq: int

    def age_ms(self, t_ns: int) -> float:
        """How much older its source frame is than time `t_ns` (e.g. the current frame's), ms."""
        return (int(t_ns) - self.source_t_ns) / 1e6


class AsyncStage(Stage):
    """Run `fn(frame)` on a worker thread on the newest frame; the chain gets the latest result at once.

    In the chain, `stage(frame)` hands the frame to the worker (replacing any frame not yet started:
    latest value, never a queue) and returns `frame.with_data(**{key: AsyncResult | None})` with
    the most recent finished result. Until `start()` (i.e. in `Runner.run_once`), `fn` runs inline
    so results are deterministic. An exception in `fn` is caught, counted and logged rate-limited;
    the previous result is kept and the frame carries an error entry.

    Args:
        fn: LiveFrame -> value (e.g. a depth map).
        name: stage name (default fn's name).
        key: `LiveFrame.data` key of the result (default `name`).
        window: latency statistics window.
    """

    def __init__(self, fn: Callable[[LiveFrame], Any], name: str | None = None, key: str | None = None,
                 window: int = 1024) -> None:
        super().__init__(name or getattr(fn, "__name__", "async"), fn)
        self.key = key or self.name
        self.compute_stats = LatencyStats(window)
        self._in = LatestValue[LiveFrame](f"{self.name}:in")
        self._out = LatestValue[AsyncResult](f"{self.name}:out")
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._n_computed = 0
        self._n_errors = 0
        self._n_dropped = 0
        self._last_error: str | None = None
        self._log = _RateLimitedLog()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _compute(self, frame: LiveFrame) -> None:
        t0 = time.perf_counter_ns()
        try:
            value = self.fn(frame)
        except Exception as exc:  # never kill the worker
            with self._lock:
                self._n_errors += 1
                self._last_error = f"{type(exc).__name__}: {exc}"
            self._log(f"async stage {self.name!r}", exc)
            return
        ms = (time.perf_counter_ns() - t0) / 1e6
        self.compute_stats.record(ms)
        with self._lock:
            self._n_computed += 1
            self._last_error = None
            seq = self._n_computed
        self._out.put(AsyncResult(value, frame.t_ns, frame.frame_number, ms, now_ns(), seq))

    def _work(self) -> None:
        seq = 0
        while not self._stop.is_set():
            got = self._in.wait_newer(seq, 0.05)
            if got is None:
                continue
            frame, _t, new_seq = got
            with self._lock:
                self._n_dropped += new_seq - seq - 1
            seq = new_seq
            self._compute(frame)

    def __call__(self, frame: LiveFrame) -> LiveFrame:
        if self.running:
            self._in.put(frame, frame.t_ns)
        else:
            self._compute(frame)
        result, _t, _seq = self._out.get()
        with self._lock:
            err = self._last_error
        out = frame.with_data(**{self.key: result})
        if err is not None:
            out = out.replace(errors=out.errors + (f"{self.name}: {err}",))
        return out

    def start(self) -> None:
        if self.running:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._work, name=f"endoar-async-{self.name}", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                logger.warning("async stage %r did not stop within %.1f s", self.name, timeout)
        self._thread = None

    def wait_idle(self, timeout: float = 5.0) -> bool:
        """Wait until the worker has taken the newest input and finished it (for tests / shutdown)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                handled = self._n_computed + self._n_errors + self._n_dropped
            if handled >= self._in.seq:
                return True
            time.sleep(0.002)
        return False

    def counters(self) -> dict:
        """{"submitted", "computed", "dropped", "errors"}: inputs handed over, results, inputs overwritten unseen, failures."""
        with self._lock:
            return {"submitted": self._in.seq, "computed": self._n_computed, "dropped": self._n_dropped,
                    "errors": self._n_errors}


def _as_stage(x) -> Stage:
    if isinstance(x, Stage):
        return x
    if callable(x):
        return Stage(getattr(x, "__name__", type(x).__name__), x)
    raise TypeError(f"stages: expected Stage objects or callables, got {type(x).__name__}")


def pose_stage(buffer: PoseBuffer, *, name: str = "camera", tool_from_output=None, latency_ns: int = 0,
               frame_latency_ns: int = 0, wait_ms: float = 0.0) -> Stage:
    """Sync stage: `poses[name]` = the buffer's pose at the frame's acquisition time.

    Args:
        buffer: the tool's PoseBuffer (filled by the runner from the tracker sources).
        name: key in `LiveFrame.poses` and the stage name is `"sync:<name>"`.
        tool_from_output: (4, 4) attached frame, e.g. `sensor_from_camera` (hand-eye inverse) so that
            the result is world_from_camera (eq. 4.1); identity by default.
        latency_ns: tracker latency to compensate (`PoseBuffer.pose_at`), ns.
        frame_latency_ns: how long after acquisition the frame was stamped, ns (0 when the video
            source stamps acquisition times, as ours do).
        wait_ms: wait at most this long for the tracker sample that brackets the frame (it arrives
            `latency` after the frame time) instead of extrapolating; 0 never waits.
    """
    tool_from_out = None if tool_from_output is None else np.asarray(tool_from_output, dtype=np.float64)

    def sync(frame: LiveFrame) -> LiveFrame:
        t = frame.t_ns - int(frame_latency_ns)
        if wait_ms > 0:
            buffer.wait_until(t + int(latency_ns), wait_ms / 1000.0)
        pose = buffer.pose_at(t, latency_ns)
        if tool_from_out is not None:
            pose = pose.compose(tool_from_out, name)
        return frame.with_pose(name, pose)

    return Stage(f"sync:{name}", sync)


def undistort_stage(camera, name: str = "undistort") -> Stage:
    """Replace the image by its undistorted version (CameraModel.undistort_image); keeps `data["raw_image"]`."""

    def undistort(frame: LiveFrame) -> LiveFrame:
        return frame.replace(image=camera.undistort_image(frame.image), data={**frame.data, "raw_image": frame.image})

    return Stage(name, undistort)


# ---------------------------------------------------------------------- sinks
class _SinkWorker:
    """One sink on its own thread, fed through a latest-value slot."""

    def __init__(self, sink, log: _RateLimitedLog) -> None:
        self.sink = sink
        self.write = sink.write if hasattr(sink, "write") else sink
        if not callable(self.write):
            raise TypeError(f"sinks: expected objects with write(frame) or callables, got {type(sink).__name__}")
        self.name = getattr(sink, "name", None) or type(sink).__name__
        self.slot = LatestValue[LiveFrame](f"sink:{self.name}")
        self.stats = LatencyStats()
        self.written = 0
        self.errors = 0
        self.dropped = 0
        self.done_seq = 0
        self._log = log
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def write_now(self, frame: LiveFrame) -> None:
        t0 = time.perf_counter_ns()
        try:
            self.write(frame)
            self.written += 1
        except Exception as exc:
            self.errors += 1
            self._log(f"sink {self.name!r}", exc)
        self.stats.record((time.perf_counter_ns() - t0) / 1e6)

    def _work(self) -> None:
        seq = 0
        while True:
            got = self.slot.wait_newer(seq, 0.05)
            if got is None:
                if self._stop.is_set():
                    return
                continue
            frame, _t, new_seq = got
            self.dropped += new_seq - seq - 1
            seq = new_seq
            self.write_now(frame)
            self.done_seq = seq

    def start(self) -> None:
        self._stop.clear()
        self._thread = threading.Thread(target=self._work, name=f"endoar-sink-{self.name}", daemon=True)
        self._thread.start()

    def stop(self, timeout: float) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
        self._thread = None

    def idle(self) -> bool:
        return self.done_seq >= self.slot.seq


# ---------------------------------------------------------------------- statistics record
@dataclass(frozen=True)
class RunnerStats:
    """Counters and latency summaries of a runner (see `Runner.stats`).

    Attributes:
        frames_in: video frames received.
        frames_processed: frames that went through the stages.
        frames_dropped: frames overwritten in the frame slot before the pipeline took them.
        stages: stage name -> {"calls", "errors", latency summary (`LatencyStats.summary`)} (+ async counters).
        capture_to_output: end-to-end latency summary (frame acquisition to end of stages).
        sinks: sink name -> {"written", "dropped", "errors", latency summary}.
        sources: source name -> {"items", "done", "error"}.
        tracking_samples: tracker samples received.
    """

    frames_in: int
    frames_processed: int
    frames_dropped: int
    stages: dict
    capture_to_output: dict
    sinks: dict
    sources: dict
    tracking_samples: int

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# ---------------------------------------------------------------------- the runner
class Runner:
    """Sources -> stages -> sinks; owns the threads, the slots and the clock (module docstring).

    Args:
        sources: Source objects (context manager + iterator), or a mapping name -> source.
        stages: Stage objects or callables `LiveFrame -> LiveFrame`, run in order per frame.
        sinks: objects with `write(frame)` or callables, each on its own thread when running.
        buffers: PoseBuffers that receive every TrackingSample (each keeps its own tool).
        clock: host monotonic clock, ns (`now_ns`); end-to-end latency = clock() - frame.t_ns.
        stats_window: latency statistics window per stage.
        log_every_s: log per-stage p50/p95 this often while running (0: never).
        stop_on_source_end: stop the pipeline loop once every source is exhausted and the last
            frame was processed (`wait()` returns then); otherwise, or without sources (frames
            pushed with `feed`), keep waiting for frames until `stop()`.
        frame_ready: optional delay line for a tracker slower than the video: a predicate on a
            VideoFrame (e.g. "the tracker sample bracketing its time has arrived"). The runner then
            keeps the last `frame_history` frames and processes the newest *ready* one (older ones
            are dropped and counted), so the pipeline thread never sleeps waiting for a pose and
            the throughput stays that of the video; only the display latency grows by the wait.
            Once the sources are exhausted the remaining frames are processed as they are.
        frame_history: frames the delay line keeps (bounded memory), >= 1.
    """

    def __init__(self, sources: Sequence | Mapping = (), stages: Sequence = (), sinks: Sequence = (), *,
                 buffers: Iterable[PoseBuffer] = (), clock: Callable[[], int] = now_ns, stats_window: int = 1024,
                 log_every_s: float = 10.0, stop_on_source_end: bool = True,
                 frame_ready: Callable[[VideoFrame], bool] | None = None, frame_history: int = 8) -> None:
        if isinstance(sources, Mapping):
            self.sources = {str(k): v for k, v in sources.items()}
        else:
            self.sources = {f"{type(s).__name__}:{i}": s for i, s in enumerate(sources)}
        self.stages: list[Stage] = [_as_stage(s) for s in stages]
        names = [s.name for s in self.stages]
        if len(set(names)) != len(names):
            raise ValueError(f"stages: names must be unique, got {names}")
        self._log = _RateLimitedLog()
        self._sinks = [_SinkWorker(s, self._log) for s in sinks]
        self.buffers = list(buffers)
        self.clock = clock
        self.log_every_s = float(log_every_s)
        self.stop_on_source_end = bool(stop_on_source_end)
        if int(frame_history) < 1:
            raise ValueError(f"frame_history: expected >= 1 frames, got {frame_history}")
        self.frame_ready = frame_ready
        self._pending: collections.deque = collections.deque(maxlen=int(frame_history))  # (seq, frame)
        self._pending_lost = 0  # frames pushed out of the delay line before they were ready
        self.frames = LatestValue[VideoFrame]("frames")
        self.output = LatestValue[LiveFrame]("output")
        self.slots: dict[str, LatestValue] = {"tracking": LatestValue[TrackingSample]("tracking")}
        for name in self.sources:
            self.slots.setdefault(name, LatestValue(name))
        self._stage_stats = {s.name: LatencyStats(stats_window) for s in self.stages}
        self._stage_calls = {s.name: 0 for s in self.stages}
        self._stage_errors = {s.name: 0 for s in self.stages}
        self._e2e = LatencyStats(stats_window)
        self._lock = threading.Lock()
        self._processed = 0
        self._dropped = 0
        self._processed_seq = 0
        self._n_tracking = 0
        self._source_info = {name: {"items": 0, "done": False, "error": None} for name in self.sources}
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._pipeline_done = threading.Event()
        self._running = False
        self._last_log = time.monotonic()

    # ------------------------------------------------------------------ synchronous path
    def process(self, frame: VideoFrame | LiveFrame, dropped_before: int = 0) -> LiveFrame:
        """Run the stages on one frame (no sinks); errors are caught per stage."""
        live = frame if isinstance(frame, LiveFrame) else LiveFrame.from_video(frame, dropped_before)
        stage_ms: dict[str, float] = {}
        for stage in self.stages:
            t0 = time.perf_counter_ns()
            try:
                out = stage(live)
                if not isinstance(out, LiveFrame):
                    raise TypeError(f"stage returned {type(out).__name__}, expected LiveFrame")
                live = out
            except Exception as exc:  # never kill the live pipeline
                with self._lock:
                    self._stage_errors[stage.name] += 1
                self._log(f"stage {stage.name!r}", exc)
                live = live.replace(errors=live.errors + (f"{stage.name}: {type(exc).__name__}: {exc}",))
            ms = (time.perf_counter_ns() - t0) / 1e6
            stage_ms[stage.name] = ms
            self._stage_stats[stage.name].record(ms)
            with self._lock:
                self._stage_calls[stage.name] += 1
        live = live.replace(stage_ms={**live.stage_ms, **stage_ms})
        self._e2e.record((int(self.clock()) - live.t_ns) / 1e6)
        with self._lock:
            self._processed += 1
        self.output.put(live)
        return live

    def run_once(self, frame: VideoFrame | LiveFrame) -> LiveFrame:
        """Stages then every sink, synchronously in the calling thread. Returns the output frame."""
        out = self.process(frame)
        for sink in self._sinks:
            sink.write_now(out)
        return out

    def feed(self, item, source: str = "manual") -> None:
        """Route one source item as a source thread would (VideoFrame -> frame slot, TrackingSample -> buffers)."""
        if isinstance(item, VideoFrame):
            if self.frame_ready is not None:
                with self._lock:
                    if len(self._pending) == self._pending.maxlen:
                        self._pending_lost += 1
                    self._pending.append((self.frames.seq + 1, item))
            self.frames.put(item, item.t_ns)
        elif isinstance(item, TrackingSample):
            for b in self.buffers:
                b.add(item)
            self.slots["tracking"].put(item, item.t_ns)
            with self._lock:
                self._n_tracking += 1
        else:
            slot = self.slots.get(source)
            if slot is None:
                slot = self.slots[source] = LatestValue(source)
            slot.put(item, getattr(item, "t_ns", None))

    # ------------------------------------------------------------------ threaded mode
    def _source_loop(self, name: str, source) -> None:
        info = self._source_info[name]
        try:
            with source:
                for item in source:
                    if self._stop.is_set():
                        break
                    self.feed(item, name)
                    info["items"] += 1
        except Exception as exc:
            info["error"] = f"{type(exc).__name__}: {exc}"
            self._log(f"source {name!r}", exc)
        finally:
            info["done"] = True  # the pipeline loop polls for this

    def _sources_done(self) -> bool:
        return all(info["done"] for info in self._source_info.values())

    def _next_ready(self, last_seq: int) -> tuple[VideoFrame, int, int] | None:
        """Delay line: (frame, seq, dropped) of the newest ready pending frame, removing it and older ones."""
        flush = self.stop_on_source_end and self.sources and self._sources_done()
        with self._lock:
            items = list(self._pending)
        pick = None
        for i in range(len(items) - 1, -1, -1):
            seq, frame = items[i]
            if seq > last_seq and (flush or self.frame_ready(frame)):
                pick = i
                break
        if pick is None:
            return None
        seq, frame = items[pick]
        with self._lock:
            while self._pending and self._pending[0][0] <= seq:
                self._pending.popleft()
        return frame, seq, seq - last_seq - 1

    def _take(self, seq: int) -> tuple[VideoFrame, int, int] | None:
        """(frame, its seq, frames dropped since `seq`) of the next frame to process, or None for now."""
        if self.frame_ready is not None:
            got = self._next_ready(seq)
            if got is None:
                time.sleep(0.002)  # a new frame or tracker sample may make one ready
            return got
        got = self.frames.wait_newer(seq, 0.02)
        if got is None:
            return None
        frame, _t, new_seq = got
        return frame, new_seq, new_seq - seq - 1

    def _pipeline_loop(self) -> None:
        seq = 0
        try:
            while not self._stop.is_set():
                got = self._take(seq)
                if got is None:
                    if (self.stop_on_source_end and self.sources and self._sources_done()
                            and self.frames.seq <= seq):
                        break
                    self._maybe_log()
                    continue
                frame, seq, dropped = got
                with self._lock:
                    self._dropped += dropped
                out = self.process(frame, dropped)
                for sink in self._sinks:
                    sink.slot.put(out, out.t_ns)
                self._processed_seq = seq
                self._maybe_log()
        finally:
            self._pipeline_done.set()

    def _maybe_log(self) -> None:
        if self.log_every_s <= 0 or time.monotonic() - self._last_log < self.log_every_s:
            return
        self._last_log = time.monotonic()
        parts = []
        for name, st in self._stage_stats.items():
            s = st.summary()
            if s["n"]:
                parts.append(f"{name} p50 {s['p50_ms']:.1f} / p95 {s['p95_ms']:.1f} ms")
        e = self._e2e.summary()
        if e["n"]:
            parts.append(f"capture->output p50 {e['p50_ms']:.1f} / p95 {e['p95_ms']:.1f} ms")
        logger.info("pipeline latency: %s; dropped %d frames", "; ".join(parts) or "no frames", self._dropped)

    def start(self) -> "Runner":
        """Start async stages, sink threads, the pipeline thread and one thread per source."""
        if self._running:
            return self
        self._stop.clear()
        self._pipeline_done.clear()
        self._running = True
        for stage in self.stages:
            stage.start()
        for sink in self._sinks:
            sink.start()
        t = threading.Thread(target=self._pipeline_loop, name="endoar-pipeline", daemon=True)
        t.start()
        self._threads = [t]
        for name, source in self.sources.items():
            st = threading.Thread(target=self._source_loop, args=(name, source), name=f"endoar-source-{name}",
                                  daemon=True)
            st.start()
            self._threads.append(st)
        return self

    def wait(self, timeout: float | None = None) -> bool:
        """Wait until every source is exhausted, the newest frame was processed and the sinks wrote it.

        Returns:
            True when done within `timeout` seconds (None: no limit).
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            done = (self._sources_done() and self._processed_seq >= self.frames.seq
                    and all(s.idle() for s in self._sinks))
            if done:
                return True
            if deadline is not None and time.monotonic() > deadline:
                return False
            time.sleep(0.002)

    def stop(self, timeout: float = 2.0) -> None:
        """Stop every thread (sources are left at their next item; blocking ones are daemon threads)."""
        self._stop.set()
        for t in self._threads:
            t.join(timeout)
            if t.is_alive():
                logger.warning("thread %s did not stop within %.1f s", t.name, timeout)
        for stage in self.stages:
            stage.stop(timeout)
        for sink in self._sinks:
            sink.stop(timeout)
        self._threads = []
        self._running = False

    @property
    def running(self) -> bool:
        return self._running

    def __enter__(self) -> "Runner":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def run(self, timeout: float | None = None) -> RunnerStats:
        """start(), wait until the sources are exhausted (or `timeout`), stop(); returns the statistics."""
        self.start()
        try:
            if not self.wait(timeout):
                logger.warning("runner: sources not exhausted within %s s, stopping", timeout)
        finally:
            self.stop()
        return self.stats()

    # ------------------------------------------------------------------ statistics
    def stats(self) -> RunnerStats:
        """A snapshot of counters and latency summaries."""
        stages = {}
        for stage in self.stages:
            entry = {"calls": self._stage_calls[stage.name], "errors": self._stage_errors[stage.name],
                     **self._stage_stats[stage.name].summary()}
            if isinstance(stage, AsyncStage):
                c = stage.counters()
                entry["async"] = {**c, "compute": stage.compute_stats.summary()}
                entry["errors"] += c["errors"]
            stages[stage.name] = entry
        sinks = {}
        for s in self._sinks:
            key = s.name if s.name not in sinks else f"{s.name}:{len(sinks)}"
            sinks[key] = {"written": s.written, "dropped": s.dropped, "errors": s.errors, **s.stats.summary()}
        with self._lock:
            return RunnerStats(
                frames_in=self.frames.seq, frames_processed=self._processed, frames_dropped=self._dropped,
                stages=stages, capture_to_output=self._e2e.summary(), sinks=sinks,
                sources={k: dict(v) for k, v in self._source_info.items()}, tracking_samples=self._n_tracking,
            )
