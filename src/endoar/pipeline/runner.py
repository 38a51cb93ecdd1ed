"""The one runner of the live AR chain: sources -> `ARPipeline` -> sinks, on a simulated or the wall clock.

    runner = Runner(pipeline, video=SimulatedEndoscopeSource(scene, traj, t0_ns=0),
                    tracker=SimulatedEMTracker(traj, ..., t0_ns=0), clock=SimulatedClock(),
                    video_latency=LatencyModel(0.1, 0.008), sinks=[recorder_sink, slicer_sink])
    for frame in runner:            # simulated: deterministic, synchronous, one ARFrame per video frame
        ...
    runner = Runner(pipeline, video=VideoCaptureSource(0), tracker=IGTLTrackerSource(...))   # wall clock
    with runner: ...                # threads: one per source, the chain, the depth worker, each sink
    runner.summary()                # frames, drops, not-OK fraction, per-stage p50/p95, latencies

Simulated clock (the twin): the video source's frames carry their capture time; a frame reaches the host
`video_latency` later (modelled, with jitter; arrivals kept in order). Before a frame is processed every
tracker sample stamped (arrival) at or before the frame's arrival goes into the pose buffer; the clock is
set to the arrival and the chain runs; sinks are called in order. Nothing depends on how fast the machine
is: the depth's readiness and the display cost come from the chain's latency models.

Wall clock (devices): one thread per source feeds the frame slot (a `LatestValue`, never a queue) and the
pose buffer; the chain's thread takes the newest frame (frames that arrived meanwhile are dropped and
counted) or, with `frame_ready` (a delay line for a tracker slower than the video), the newest frame
whose bracketing tracker sample has arrived; each sink has its own thread and latest-value slot, so a slow
sink never slows the chain. A failing stage is caught by the chain, a failing sink or source here: the
live pipeline keeps running.

`recorder` (a `McapRecorder`): every tracker sample, the raw frames (`/video`), the overlays
(`endoar.pipeline.sinks.TOPIC_OVERLAY`), each new depth result (`/depth`) and every annotation. Failures to write are counted
and logged, never raised into the chain.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from typing import Callable, Iterator, Mapping, Sequence

from endoar.pipeline.chain import ARPipeline, StageTimes
from endoar.pipeline.clock import WALL_CLOCK, LatencyModel, is_simulated
from endoar.pipeline.stages import ARFrame, RateLimitedLog
from endoar.streams.latest import LatestValue
from endoar.pipeline.sinks import RecorderSink
from endoar.streams.records import TrackingSample, VideoFrame

__all__ = ["Runner", "retain_freed_memory"]

logger = logging.getLogger(__name__)

_RETAINED: bool | None = None  # retain_freed_memory() done (True / False: not glibc), None: not yet


def retain_freed_memory(mmap_threshold_mb: int = 32, trim_threshold_mb: int = 128, top_pad_mb: int = 64) -> bool:
    """Keep freed memory in this process's heap (glibc `mallopt`), once per process; False where not glibc.

    Every frame the chain allocates and frees a few MB of numpy temporaries (a 256 x 256 float64 map is 512 kB,
    a 512 x 512 RGB frame 768 kB). glibc's default serves blocks this size with fresh `mmap`s, or trims
    the heap after they are freed, so each frame pays the kernel's page faults again: measured here, the
    depth warp ran 3x slower that way (25 -> 8.5 ms of CPU time per 256 x 256 warp, ~5,800 page faults a
    call). Blocks under `mmap_threshold_mb` then come from the heap, and up to `trim_threshold_mb` of free
    heap stays mapped (`top_pad_mb` is added when the heap grows), so the process's resident memory can stay
    up to about that much above its live data. It changes no result.
    """
    global _RETAINED
    if _RETAINED is not None:
        return _RETAINED
    _RETAINED = False
    try:
        import ctypes
        import ctypes.util

        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    m_trim_threshold, m_top_pad, m_mmap_threshold = -1, -2, -3  # glibc's malloc.h
    ok = all(mallopt(param, int(mb) << 20) == 1 for param, mb in ((m_mmap_threshold, mmap_threshold_mb),
                                                                (m_trim_threshold, trim_threshold_mb),
                                                                (m_top_pad, top_pad_mb)))
    _RETAINED = bool(ok)
    logger.debug("retain_freed_memory: mallopt %s", "set" if ok else "refused")
    return _RETAINED



class _Sink:
    """One sink: `write(frame)` or a callable; on its own thread with a latest-value slot when threaded."""

    def __init__(self, sink, log: RateLimitedLog) -> None:
        self.write = sink.write if hasattr(sink, "write") else sink
        if not callable(self.write):
            raise TypeError(f"sinks: expected objects with write(frame) or callables, got {type(sink).__name__}")
        self.name = getattr(sink, "name", None) or getattr(sink, "__name__", None) or type(sink).__name__
        self.slot = LatestValue[ARFrame](f"sink:{self.name}")
        self.written = self.errors = self.dropped = self.done_seq = 0
        self.times = StageTimes(1024)
        self._log = log
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def write_now(self, frame: ARFrame) -> None:
        t0 = time.perf_counter()
        try:
            self.write(frame)
            self.written += 1
        except Exception as exc:  # a failing sink never stops the chain
            self.errors += 1
            self._log(f"sink {self.name!r}", exc)
        self.times.record("write", 1e3 * (time.perf_counter() - t0))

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

    def summary(self) -> dict:
        t = self.times.summary("write")
        return {"written": self.written, "dropped": self.dropped, "errors": self.errors, "p50_ms": t["p50_ms"],
                "p95_ms": t["p95_ms"]}


class Runner:
    """Feeds an ARPipeline from a video and a tracker source and hands its frames to sinks (module docstring).

    Args:
        pipeline: the ARPipeline.
        video: a Source of VideoFrame (`VideoCaptureSource`, `SimulatedEndoscopeSource` - whose
            `iter_with_truth` is used on a simulated clock -, an MCAP replay), or None to `feed` frames.
        tracker: a Source of TrackingSample, or None.
        sinks: objects with `write(ARFrame)` or callables.
        clock: `WALL_CLOCK` (threads) or a `SimulatedClock` (synchronous, deterministic).
        video_latency: capture -> arrival latency of a frame on a simulated clock (LatencyModel; None: 0).
        recorder: a `McapRecorder` (module docstring), or None.
        log_every_s: log per-stage p50 / p95 this often while threaded (0: never).
        stop_on_source_end: threaded: `wait()` returns once the sources are exhausted.
        frame_ready: threaded delay line: a predicate on a VideoFrame ("its bracketing tracker sample has
            arrived"); the newest ready frame of the last `frame_history` is processed.
        frame_history: frames the delay line keeps, >= 1.
        retain_memory: keep freed memory in the process (`retain_freed_memory`, once per process): the
            chain's per-frame temporaries then cost no page faults.
    """

    def __init__(self, pipeline: ARPipeline, video=None, tracker=None, *, sinks: Sequence = (),
                 clock: Callable[[], int] = WALL_CLOCK, video_latency: LatencyModel | None = None, recorder=None,
                 log_every_s: float = 10.0, stop_on_source_end: bool = True,
                 frame_ready: Callable[[VideoFrame], bool] | None = None, frame_history: int = 8,
                 retain_memory: bool = True) -> None:
        if not isinstance(pipeline, ARPipeline):
            raise TypeError(f"pipeline: expected an ARPipeline, got {type(pipeline).__name__}")
        if int(frame_history) < 1:
            raise ValueError(f"frame_history: expected >= 1 frames, got {frame_history}")
        if retain_memory:
            retain_freed_memory()
        self.pipeline = pipeline
        self.video = video
        self.tracker = tracker
        self.clock = clock
        self.simulated = is_simulated(clock)
        self.video_latency = video_latency
        self.recorder = recorder
        self._log = RateLimitedLog()
        all_sinks = list(sinks)
        if recorder is not None:
            all_sinks.append(RecorderSink(recorder))
            pipeline.on_annotation.append(lambda a: recorder.write_annotation(a.to_dict(), t_ns=a.created_t_ns))
        self._sinks = [_Sink(s, self._log) for s in all_sinks]
        self.log_every_s = float(log_every_s)
        self.stop_on_source_end = bool(stop_on_source_end)
        self.frame_ready = frame_ready
        self._pending: collections.deque = collections.deque(maxlen=int(frame_history))  # (seq, frame)
        self.frames = LatestValue[VideoFrame]("frames")
        self._lock = threading.Lock()
        self.frames_in = self.frames_processed = self.frames_dropped = self.tracking_samples = 0
        self.record_errors = 0
        self._processed_seq = 0
        self.sources = {k: v for k, v in (("video", video), ("tracker", tracker)) if v is not None}
        self._source_info = {name: {"items": 0, "done": False, "error": None} for name in self.sources}
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._running = False
        self._last_log = time.monotonic()
        # simulated clock
        self._video_it: Iterator | None = None
        self._tracker_it: Iterator | None = None
        self._next_sample: TrackingSample | None = None
        self._last_arrival = None
        self._done = False
        self.last: ARFrame | None = None
        #: what the chain runs on (depth / pose source, compensation, calibration), set by its builder
        self.describe: dict = {}

    # ------------------------------------------------------------------ routing
    def _record_tracking(self, sample: TrackingSample) -> None:
        if self.recorder is None:
            return
        try:
            self.recorder.write_tracking(sample)
        except Exception as exc:  # a full disk must not stop tracking
            self.record_errors += 1
            self._log("recorder", exc)

    def feed(self, item) -> None:
        """Route one item as a source would: a TrackingSample to the pose buffer (and the recorder), a
        VideoFrame to the frame slot (threaded runs; `run_once` processes one directly)."""
        if isinstance(item, TrackingSample):
            self.pipeline.add_tracking(item)
            self._record_tracking(item)
            with self._lock:
                self.tracking_samples += 1
        elif isinstance(item, VideoFrame):
            if self.frame_ready is not None:
                with self._lock:
                    self._pending.append((self.frames.seq + 1, item))
            self.frames.put(item, item.t_ns)
            with self._lock:
                self.frames_in += 1
        else:
            raise TypeError(f"feed: expected a TrackingSample or a VideoFrame, got {type(item).__name__}")

    def _emit(self, out: ARFrame, threaded: bool) -> None:
        with self._lock:
            self.frames_processed += 1
        self.last = out
        for sink in self._sinks:
            if threaded:
                sink.slot.put(out, out.t_ns)
            else:
                sink.write_now(out)

    def run_once(self, frame: VideoFrame, truth=None) -> ARFrame:
        """The chain on one frame now (clock()), then every sink, in the calling thread."""
        out = self.pipeline.process(frame, int(self.clock()), truth, simulated=self.simulated)
        self._emit(out, threaded=False)
        return out

    # ------------------------------------------------------------------ simulated clock
    def _open_simulated(self) -> None:
        if self.video is None:
            raise ValueError("a simulated run needs a video source")
        it = getattr(self.video, "iter_with_truth", None)
        self._video_it = it() if callable(it) else ((f, None) for f in self.video)
        self._tracker_it = iter(self.tracker) if self.tracker is not None else iter(())

    def _feed_tracker_until(self, t_ns: int) -> None:
        while True:
            if self._next_sample is None:
                self._next_sample = next(self._tracker_it, None)
                if self._next_sample is None:
                    return
            if self._next_sample.t_ns > t_ns:
                return
            self.feed(self._next_sample)
            self._next_sample = None

    @property
    def done(self) -> bool:
        return self._done

    def step(self) -> ARFrame:
        """Simulated clock: the next video frame through the chain and the sinks.

        Raises:
            StopIteration: the video ended. RuntimeError: not on a simulated clock.
        """
        if not self.simulated:
            raise RuntimeError("step(): only on a simulated clock; use start() / run() on the wall clock")
        if self._video_it is None:
            self._open_simulated()
        c0 = time.perf_counter()
        try:
            frame, truth = next(self._video_it)
        except StopIteration:
            self._done = True
            raise
        self.pipeline.times.record("render", 1e3 * (time.perf_counter() - c0))
        with self._lock:
            self.frames_in += 1
        arrival = int(frame.t_ns) + (self.video_latency.sample_ns() if self.video_latency is not None else 0)
        if self._last_arrival is not None:
            arrival = max(arrival, self._last_arrival)  # frames reach the host in order
        self._last_arrival = arrival
        self._feed_tracker_until(arrival)
        self.clock.set(arrival)
        out = self.pipeline.process(frame, arrival, truth, simulated=True)
        self._emit(out, threaded=False)
        return out

    def __iter__(self) -> Iterator[ARFrame]:
        while True:
            try:
                yield self.step()
            except StopIteration:
                return

    def run_frames(self, n: int | None = None) -> list[ARFrame]:
        """Simulated clock: step `n` frames (default to the end); the ARFrames in order (tests: small runs)."""
        out = []
        for f in self:
            out.append(f)
            if n is not None and len(out) >= n:
                break
        return out

    # ------------------------------------------------------------------ wall clock (threads)
    def _source_loop(self, name: str, source) -> None:
        info = self._source_info[name]
        try:
            with source:
                for item in source:
                    if self._stop.is_set():
                        break
                    self.feed(item)
                    info["items"] += 1
        except Exception as exc:
            info["error"] = f"{type(exc).__name__}: {exc}"
            self._log(f"source {name!r}", exc)
        finally:
            info["done"] = True

    def _sources_done(self) -> bool:
        return all(info["done"] for info in self._source_info.values())

    def _next_ready(self, last_seq: int):
        flush = self.stop_on_source_end and self.sources and self._sources_done()
        with self._lock:
            items = list(self._pending)
        for i in range(len(items) - 1, -1, -1):
            seq, frame = items[i]
            if seq > last_seq and (flush or self.frame_ready(frame)):
                with self._lock:
                    while self._pending and self._pending[0][0] <= seq:
                        self._pending.popleft()
                return frame, seq, seq - last_seq - 1
        return None

    def _take(self, seq: int):
        if self.frame_ready is not None:
            got = self._next_ready(seq)
            if got is None:
                time.sleep(0.002)
            return got
        got = self.frames.wait_newer(seq, 0.02)
        if got is None:
            return None
        frame, _t, new_seq = got
        return frame, new_seq, new_seq - seq - 1

    def _pipeline_loop(self) -> None:
        seq = 0
        while not self._stop.is_set():
            got = self._take(seq)
            if got is None:
                if self.stop_on_source_end and self.sources and self._sources_done() and self.frames.seq <= seq:
                    break
                self._maybe_log()
                continue
            frame, seq, dropped = got
            with self._lock:
                self.frames_dropped += dropped
            try:
                out = self.pipeline.process(frame, int(self.clock()), None, dropped)
            except Exception as exc:  # a frame of the wrong size, ...: flagged in the log, the run goes on
                self._log("pipeline", exc)
                self._processed_seq = seq
                continue
            self._emit(out, threaded=True)
            self._processed_seq = seq
            self._maybe_log()

    def _maybe_log(self) -> None:
        if self.log_every_s <= 0 or time.monotonic() - self._last_log < self.log_every_s:
            return
        self._last_log = time.monotonic()
        lat = self.pipeline.latency_summary()
        parts = [f"{k} p50 {v['p50_ms']:.1f} / p95 {v['p95_ms']:.1f} ms" for k, v in lat.items() if v.get("n")]
        logger.info("pipeline latency: %s; dropped %d frames", "; ".join(parts) or "no frames", self.frames_dropped)

    def start(self) -> "Runner":
        """Wall clock: start the depth worker, the sink threads, the chain's thread and one thread per source."""
        if self.simulated:
            raise RuntimeError("start(): a simulated run is stepped (iterate the runner), not threaded")
        if self._running:
            return self
        self._stop.clear()
        self._running = True
        self.pipeline.start()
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
        """Wait until every source is exhausted, the newest frame was processed and the sinks wrote it."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            if (self._sources_done() and self._processed_seq >= self.frames.seq
                    and all(s.idle() for s in self._sinks)):
                return True
            if deadline is not None and time.monotonic() > deadline:
                return False
            time.sleep(0.002)

    def stop(self, timeout: float = 2.0) -> None:
        """Close closable sources (ends blocked reads), then stop every thread."""
        if self._running:
            for name, src in self.sources.items():
                halt = getattr(src, "stop", None) or getattr(src, "close", None)
                if callable(halt):
                    try:
                        halt()
                    except Exception as exc:
                        logger.warning("source %r: stopping failed: %s: %s", name, type(exc).__name__, exc)
        self._stop.set()
        for t in self._threads:
            t.join(timeout)
            if t.is_alive():
                logger.warning("thread %s did not stop within %.1f s", t.name, timeout)
        self.pipeline.stop(timeout)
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

    def run(self, timeout: float | None = None) -> dict:
        """Wall clock: start(), wait until the sources are exhausted (or `timeout`), stop(); the summary.
        Simulated clock: step to the end; the summary."""
        if self.simulated:
            for _ in self:
                pass
            return self.summary()
        self.start()
        try:
            if not self.wait(timeout):
                logger.warning("runner: sources not exhausted within %s s, stopping", timeout)
        finally:
            self.stop()
        return self.summary()

    # ------------------------------------------------------------------ statistics
    def source_status(self) -> Mapping[str, dict]:
        return {k: dict(v) for k, v in self._source_info.items()}

    def summary(self) -> dict:
        """JSON-ready: frames, drops, not-OK fraction, status counts, per-stage latency, depth, sinks."""
        p = self.pipeline
        out = {
            "frames_in": self.frames_in, "frames_processed": self.frames_processed,
            "frames_dropped": self.frames_dropped, "tracking_samples": self.tracking_samples,
            "not_ok_fraction": p.not_ok_fraction(), "status_counts": dict(p.status_counts),
            "latency": p.latency_summary(), "latency_label": "modelled" if self.simulated else "measured",
            "stage_errors": dict(p.errors), "sinks": {s.name: s.summary() for s in self._sinks},
            "sources": self.source_status(), "n_annotations": len(p.annotations),
            "record_errors": self.record_errors,
            "depth": None if p.depth is None else p.depth.counters(),
            "video_latency": None if self.video_latency is None else self.video_latency.describe(),
        }
        return out
