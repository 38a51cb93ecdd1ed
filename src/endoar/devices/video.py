"""Video Sources: OpenCV capture (camera, file, stream URL) and the twin's simulated endoscope.

Both implement the `Source` protocol (`endoar.devices.source`) and yield `VideoFrame` records
(RGB uint8, `t_ns` = acquisition time on the host monotonic clock, the device's frame number):

    with VideoCaptureSource(0, camera_latency_s=0.06) as video:          # a frame grabber / USB scope
        for frame in video:
            frame.image, frame.t_ns

    with SimulatedEndoscopeSource(scene, trajectory, realtime=True) as video:   # the digital twin
        ...

`VideoCaptureSource` (cv2.VideoCapture)
---------------------------------------
`device` is a camera index (`0`, `"0"`), a file path, or a stream URL (`rtsp://...`, `http://...`).

- Time stamps (`timestamps="host"`, the default): `t_ns = now_ns()` right after `grab()` returns,
  minus `camera_latency_s` (acquisition = arrival - latency; the latency of the grabber and transport,
  measured once, e.g. with a flashing LED against the tracker). `timestamps="file"` (files only) stamps
  `t_ns = t0_ns + presentation time` of the frame in the file (`CAP_PROP_POS_MSEC`) instead, for offline
  replay against a recording on a known clock.
- Files: played as fast as they decode (`realtime=False`), or paced to their frame rate
  (`realtime=True`, frame k released at start + k / fps; a reader that falls more than one frame
  behind skips frames, as a live camera would, and counts them in `dropped`). The end of the file ends
  the iteration (`status` "ended").
- Live devices (camera, URL): a failed grab is retried with exponential backoff (`backoff_s`); after
  `reopen_after` failures in a row the capture is released and re-opened. `status` is "reconnecting"
  meanwhile and `last_error` says why; iteration never raises while streaming. It ends on `close()`
  (thread-safe), or after `give_up_after_s` of outage (`status` "failed") if that is set.
- A path that does not exist, or a device / file / URL OpenCV cannot open, is a `DeviceError` naming
  it, at `open()` / `__enter__`.

`SimulatedEndoscopeSource`
--------------------------
Renders the twin (`TwinScene.render`) along a `Trajectory`, at its samples (`rate_hz=None`) or
resampled at `rate_hz` (frame k at `start + k / rate_hz`, pose by SLERP), with the clock convention of
`endoar.devices.em.SimulatedEMTracker`: `t_ns = t0_ns + round((t_k - start_s) * 1e9)` where `t0_ns` is
the fixed value given, else `now_ns()` when iteration starts; `device_time_s = t_k - start_s`. A video
frame's stamp is its *acquisition* time, while an EM sample's is its arrival (measurement + latency), so
with the same `t0_ns` a `Runner` syncs the two streams (the chain's `SyncStage` compensates the EM latency). With
`realtime=True`, `t0_ns` is `now_ns()` at the start and each frame is released no earlier than its
acquisition time (rendering happens before; a slow renderer delays frames but never changes stamps).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from pathlib import Path
from typing import Iterator

import numpy as np

from endoar.errors import DeviceError
from endoar.streams.records import VideoFrame, now_ns

__all__ = ["VideoCaptureSource", "SimulatedEndoscopeSource", "STYLES"]

logger = logging.getLogger(__name__)

#: image styles of the simulated endoscope (`TwinScene.render(styles=...)`)
STYLES = ("endoscopic", "synthetic")

_DEFAULT_FPS = 25.0  # when a file does not say


def _check_backoff(backoff_s) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in backoff_s)
    except (TypeError, ValueError):
        raise DeviceError(f"backoff_s: expected (min, max) seconds, got {backoff_s!r}") from None
    if not (0 < lo <= hi and math.isfinite(hi)):
        raise DeviceError(f"backoff_s: expected (min, max) with 0 < min <= max, got {tuple(backoff_s)}")
    return lo, hi


def _to_rgb(image: np.ndarray) -> np.ndarray:
    import cv2

    if image.ndim == 2:
        return np.ascontiguousarray(image)
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


class VideoCaptureSource:
    """Frames from a camera, a video file or a stream URL via `cv2.VideoCapture` (module docstring).

    Args:
        device: camera index (int or a string of digits), file path, or URL (with "://").
        realtime: files only: pace playback to the file's frame rate (else as fast as possible).
        fps: files: the playback rate instead of the file's own (also when it has none);
            cameras: the rate requested from the driver. Hz (> 0).
        size: (width, height) requested from a camera driver, px (files and URLs: ignored).
        camera_latency_s: acquisition -> arrival latency subtracted from host stamps, s (>= 0).
        timestamps: "host" (arrival - latency, host monotonic) or "file" (files only:
            `t0_ns` + the frame's presentation time).
        t0_ns: host time of the file's time 0 for `timestamps="file"` (default: `now_ns()` at open).
        backend: a cv2.CAP_* backend (default cv2.CAP_ANY).
        backoff_s: (first, max) wait between retries of a live device that stopped delivering, s.
        reopen_after: consecutive failed grabs after which a live device is released and re-opened.
        give_up_after_s: end the iteration after this long without a frame (None: retry until `close()`).
        max_frames: stop after this many frames (None: no limit).
        name: label in logs (default derived from `device`).

    Raises:
        DeviceError: bad options (at construction); a missing path or a device that cannot be opened
            (at `open()` / `__enter__`).
    """

    def __init__(self, device, *, realtime: bool = False, fps: float | None = None, size=None,
                 camera_latency_s: float = 0.0, timestamps: str = "host", t0_ns: int | None = None,
                 backend: int | None = None, backoff_s: tuple[float, float] = (0.05, 2.0), reopen_after: int = 3,
                 give_up_after_s: float | None = None, max_frames: int | None = None, name: str | None = None) -> None:
        if isinstance(device, bool) or not isinstance(device, (int, str, Path)):
            raise DeviceError(f"device: expected a camera index, a file path or a URL, got {device!r}")
        if isinstance(device, int) or (isinstance(device, str) and device.strip().isdigit()):
            index = int(device)
            if index < 0:
                raise DeviceError(f"device: expected a camera index >= 0, got {device!r}")
            self.kind, self.target = "camera", index
        elif isinstance(device, str) and "://" in device:
            self.kind, self.target = "url", device
        else:
            if not str(device).strip():
                raise DeviceError("device: expected a camera index, a file path or a URL, got an empty string")
            self.kind, self.target = "file", str(Path(device).expanduser())
        if fps is not None and not (math.isfinite(float(fps)) and float(fps) > 0):
            raise DeviceError(f"fps: expected a rate > 0 Hz or None, got {fps!r}")
        if size is not None:
            try:
                w, h = (int(s) for s in size)
            except (TypeError, ValueError):
                raise DeviceError(f"size: expected (width, height) px, got {size!r}") from None
            if w <= 0 or h <= 0:
                raise DeviceError(f"size: expected positive (width, height) px, got {size!r}")
            size = (w, h)
        lat = float(camera_latency_s)
        if not (math.isfinite(lat) and 0.0 <= lat <= 10.0):
            raise DeviceError(f"camera_latency_s: expected 0-10 s, got {camera_latency_s!r}")
        if timestamps not in ("host", "file"):
            raise DeviceError(f"timestamps: expected 'host' or 'file', got {timestamps!r}")
        if timestamps == "file" and self.kind != "file":
            raise DeviceError(f"timestamps: 'file' needs a video file, got {self.kind} {self.target!r}")
        if int(reopen_after) < 1:
            raise DeviceError(f"reopen_after: expected >= 1 failed grabs, got {reopen_after!r}")
        if give_up_after_s is not None and not float(give_up_after_s) > 0:
            raise DeviceError(f"give_up_after_s: expected > 0 s or None, got {give_up_after_s!r}")
        if max_frames is not None and int(max_frames) < 1:
            raise DeviceError(f"max_frames: expected >= 1 or None, got {max_frames!r}")
        self.realtime = bool(realtime)
        self.fps_request = None if fps is None else float(fps)
        self.size_request = size
        self.camera_latency_ns = int(round(lat * 1e9))
        self.timestamps = timestamps
        self.t0_ns_fixed = None if t0_ns is None else int(t0_ns)
        self.backend = backend
        self.backoff_s = _check_backoff(backoff_s)
        self.reopen_after = int(reopen_after)
        self.give_up_after_s = None if give_up_after_s is None else float(give_up_after_s)
        self.max_frames = None if max_frames is None else int(max_frames)
        self.name = name or f"video:{self.target}"
        self._cap = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._iterating = False
        self._status = "idle"
        self.last_error: str | None = None
        self.frames = 0  # frames delivered
        self.dropped = 0  # frames skipped to keep real time (files)
        self.read_failures = 0  # failed grabs / decodes
        self.reopens = 0
        self.fps = float("nan")
        self.frame_count: int | None = None
        self.frame_size: tuple[int, int] | None = None
        self._t0_ns = 0

    def __repr__(self) -> str:
        return f"VideoCaptureSource({self.kind} {self.target!r}, status={self._status!r}, frames={self.frames})"

    # ------------------------------------------------------------------ lifecycle
    def _make_capture(self):
        import cv2

        backend = cv2.CAP_ANY if self.backend is None else int(self.backend)
        log = getattr(getattr(cv2, "utils", None), "logging", None)
        level = log.getLogLevel() if log is not None else None
        if log is not None:  # OpenCV prints a WARN line per backend tried; our DeviceError says it once
            log.setLogLevel(log.LOG_LEVEL_ERROR)
        try:
            cap = cv2.VideoCapture(self.target, backend)
        finally:
            if log is not None:
                log.setLogLevel(level)
        if not cap.isOpened():
            cap.release()
            return None
        if self.kind == "camera":
            if self.size_request is not None:
                cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.size_request[0])
                cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.size_request[1])
            if self.fps_request is not None:
                cap.set(cv2.CAP_PROP_FPS, self.fps_request)
        return cap

    def open(self) -> "VideoCaptureSource":
        """Open the device (idempotent).

        Raises:
            DeviceError: the path does not exist, or OpenCV cannot open the device / file / URL.
        """
        import cv2

        with self._lock:
            if self._cap is not None:
                return self
            if self._status == "closed":
                self._status = "idle"
            if self.kind == "file":
                p = Path(self.target)
                if not p.exists():
                    raise DeviceError(f"video: file {self.target!r} not found")
                if not p.is_file():
                    raise DeviceError(f"video: {self.target!r} is not a file")
            cap = self._make_capture()
            if cap is None:
                raise DeviceError(f"video: OpenCV cannot open {self.kind} {self.target!r}"
                                  + (" (not a video it can decode?)" if self.kind == "file" else ""))
            self._cap = cap
            file_fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
            if self.kind == "file":
                self.fps = self.fps_request or (file_fps if math.isfinite(file_fps) and file_fps > 0 else _DEFAULT_FPS)
                n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
                self.frame_count = n if n > 0 else None
            else:
                self.fps = file_fps if math.isfinite(file_fps) and file_fps > 0 else float("nan")
            w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH) or 0), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT) or 0)
            self.frame_size = (w, h) if w > 0 and h > 0 else None
            self._t0_ns = self.t0_ns_fixed if self.t0_ns_fixed is not None else now_ns()
            self._stop.clear()
            self._status = "open"
            logger.info("%s: opened (%s, %s px, %.3g fps, %s frames)", self.name, self.kind, self.frame_size,
                        self.fps, self.frame_count)
        return self

    def close(self) -> None:
        """End a running iteration at its next frame and release the device. Thread-safe; idempotent."""
        self._stop.set()
        with self._lock:
            if not self._iterating:
                self._release_locked()

    def _release_locked(self) -> None:
        if self._cap is not None:
            try:
                self._cap.release()
            except Exception as exc:  # pragma: no cover - driver specific
                logger.debug("%s: release failed: %s", self.name, exc)
            self._cap = None
        self._status = "closed" if self._status not in ("ended", "failed") else self._status

    def __enter__(self) -> "VideoCaptureSource":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ state
    @property
    def status(self) -> str:
        """'idle', 'open', 'streaming', 'reconnecting', 'ended' (file end / max_frames), 'failed', 'closed'."""
        return self._status

    @property
    def is_live(self) -> bool:
        """A camera or a stream (not a file)."""
        return self.kind != "file"

    @property
    def is_open(self) -> bool:
        return self._cap is not None

    def counters(self) -> dict:
        """{"frames", "dropped", "read_failures", "reopens", "status", "last_error"}: JSON-ready."""
        return {"frames": self.frames, "dropped": self.dropped, "read_failures": self.read_failures,
                "reopens": self.reopens, "status": self._status, "last_error": self.last_error}

    # ------------------------------------------------------------------ iteration
    def __iter__(self) -> Iterator[VideoFrame]:
        if self._cap is None:
            raise DeviceError(f"{self.name}: open it first (`with source: for frame in source: ...`)")
        with self._lock:
            self._iterating = True
        try:
            yield from self._frames()
        finally:
            with self._lock:
                self._iterating = False
                if self._stop.is_set():
                    self._release_locked()

    def _stamp(self, t_arrival: int, cap, k: int) -> tuple[int, float | None]:
        import cv2

        pos_ms = float(cap.get(cv2.CAP_PROP_POS_MSEC) or 0.0)
        device_time = pos_ms / 1e3 if math.isfinite(pos_ms) and (pos_ms > 0 or self.kind == "file") else None
        if self.timestamps == "file":  # the container's presentation time; k / fps if it has none
            t_media = pos_ms / 1e3 if math.isfinite(pos_ms) and (pos_ms > 0 or k == 0) else k / self.fps
            return self._t0_ns + int(round(t_media * 1e9)), t_media
        return t_arrival - self.camera_latency_ns, device_time

    def _frames(self) -> Iterator[VideoFrame]:
        cap = self._cap
        k = 0  # frame number: index in the file, or count of grabs since open
        lo, hi = self.backoff_s
        backoff = lo
        fails = 0
        outage_since: float | None = None
        start_ns: int | None = None
        period_ns = int(round(1e9 / self.fps)) if self.kind == "file" and self.realtime else 0
        self._status = "streaming"
        while not self._stop.is_set():
            if self.max_frames is not None and self.frames >= self.max_frames:
                self._status = "ended"
                return
            if period_ns:
                if start_ns is None:
                    start_ns = now_ns()
                target = start_ns + k * period_ns
                wait = target - now_ns()
                if wait > 0:
                    if self._stop.wait(wait / 1e9):
                        return
                else:
                    while -wait > period_ns:  # more than a frame late: skip as a live camera would
                        if not cap.grab():
                            self._status = "ended"
                            return
                        k += 1
                        self.dropped += 1
                        wait += period_ns
            grabbed = cap.grab()
            t_arrival = now_ns()
            image = None
            if grabbed:
                ok, image = cap.retrieve()
                if not ok or image is None:
                    image = None
            if image is None:
                self.read_failures += 1
                if self.kind == "file":
                    if grabbed:  # one undecodable frame: skip it
                        self.last_error = f"frame {k}: decode failed"
                        k += 1
                        continue
                    if self.frame_count is not None and k < self.frame_count - 1:
                        self.last_error = f"read failed at frame {k} of {self.frame_count}"
                        logger.warning("%s: %s; ending", self.name, self.last_error)
                    self._status = "ended"
                    return
                # live device: retry with backoff, re-open after `reopen_after` failures
                fails += 1
                now = time.monotonic()
                outage_since = now if outage_since is None else outage_since
                self.last_error = f"no frame from {self.kind} {self.target!r} ({fails} failed grab(s))"
                if self._status != "reconnecting":
                    logger.warning("%s: %s; retrying", self.name, self.last_error)
                self._status = "reconnecting"
                if self.give_up_after_s is not None and now - outage_since > self.give_up_after_s:
                    self._status = "failed"
                    self.last_error = f"no frame for {now - outage_since:.1f} s from {self.kind} {self.target!r}"
                    logger.error("%s: %s; giving up", self.name, self.last_error)
                    return
                if self._stop.wait(backoff):
                    return
                backoff = min(2 * backoff, hi)
                if fails % self.reopen_after == 0:
                    cap = self._reopen(cap)
                continue
            if fails:
                logger.info("%s: frames again after %d failed grab(s)", self.name, fails)
            fails, backoff, outage_since = 0, lo, None
            self._status = "streaming"
            t_ns, device_time = self._stamp(t_arrival, cap, k)
            frame = VideoFrame(t_ns=t_ns, frame_number=k, image=_to_rgb(image), device_time_s=device_time)
            k += 1
            self.frames += 1
            yield frame

    def _reopen(self, cap):
        try:
            cap.release()
        except Exception:  # pragma: no cover - driver specific
            pass
        try:
            new = self._make_capture()
        except Exception as exc:  # never raise while streaming
            new = None
            self.last_error = f"re-open failed: {type(exc).__name__}: {exc}"
        with self._lock:
            if new is not None:
                self.reopens += 1
                self._cap = new
                logger.info("%s: re-opened", self.name)
                return new
            self._cap = cap  # keep the released handle: grab() fails, and the next attempt re-opens
        return cap


class SimulatedEndoscopeSource:
    """The twin's endoscope as a video Source: renders `scene` along `trajectory` (module docstring).

    Args:
        scene: an `endoar.twin.scene.TwinScene`.
        trajectory: a `Trajectory` (times_s, world_from_camera, `at`).
        rate_hz: frame rate, Hz (None: one frame per trajectory sample).
        realtime: release frames at their acquisition times on the wall clock.
        style: "endoscopic" (the stand-in for real video) or "synthetic".
        t0_ns: host time of session time 0 (`realtime=False`; default `now_ns()` when iteration starts).
        start_s: trajectory time of frame 0 (default its first time).
        duration_s: session length, s (default to the trajectory's end).

    Raises:
        DeviceError: unknown style, a scene without `render`, a trajectory without times / poses, a
            session outside the trajectory, or a bad rate.
    """

    def __init__(self, scene, trajectory, rate_hz: float | None = None, realtime: bool = False,
                 style: str = "endoscopic", *, t0_ns: int | None = None, start_s: float | None = None,
                 duration_s: float | None = None) -> None:
        if style not in STYLES:
            raise DeviceError(f"style: expected one of {list(STYLES)}, got {style!r}")
        if not callable(getattr(scene, "render", None)):
            raise DeviceError(f"scene: expected a TwinScene (with render), got {type(scene).__name__}")
        if not (hasattr(trajectory, "times_s") and hasattr(trajectory, "world_from_camera")):
            raise DeviceError(f"trajectory: expected a Trajectory (times_s, world_from_camera), got "
                              f"{type(trajectory).__name__}")
        times = np.asarray(trajectory.times_s, dtype=np.float64)
        start = float(times[0]) if start_s is None else float(start_s)
        end = float(times[-1]) if duration_s is None else start + float(duration_s)
        if not (times[0] - 1e-9 <= start <= end <= times[-1] + 1e-9):
            raise DeviceError(f"start_s/duration_s: session [{start}, {end}] s must lie within the trajectory's "
                              f"[{times[0]}, {times[-1]}] s")
        if rate_hz is None:
            sel = (times >= start - 1e-9) & (times <= end + 1e-9)
            self._times = times[sel]
            self._poses = np.asarray(trajectory.world_from_camera, dtype=np.float64)[sel]
        else:
            rate = float(rate_hz)
            if not (math.isfinite(rate) and 0 < rate <= 10_000):
                raise DeviceError(f"rate_hz: expected 0 < rate <= 10000 Hz or None, got {rate_hz!r}")
            n = int(math.floor((end - start) * rate + 1e-9)) + 1
            self._times = start + np.arange(n) / rate  # = SimulatedEMTracker.measurement_times_s at this rate
            q = np.clip(self._times, times[0], times[-1])
            if hasattr(trajectory, "at"):
                self._poses = np.asarray(trajectory.at(q), dtype=np.float64).reshape(-1, 4, 4)
            else:
                from endoar.geometry.transforms import interpolate_transforms

                self._poses = interpolate_transforms(times, trajectory.world_from_camera, q)
        if len(self._times) == 0:
            raise DeviceError(f"start_s/duration_s: no trajectory sample in [{start}, {end}] s")
        self._times.setflags(write=False)
        self._poses.setflags(write=False)
        self.scene = scene
        self.trajectory = trajectory
        self.rate_hz = None if rate_hz is None else float(rate_hz)
        self.realtime = bool(realtime)
        self.style = style
        self.start_s = start
        self.t0_ns_fixed = None if t0_ns is None else int(t0_ns)
        self._t0_ns: int | None = None
        self._stop = threading.Event()
        self.frames = 0
        self.errors = 0
        self.dropped = 0  # frames whose rendering failed (skipped)
        self.last_error: str | None = None
        self._status = "idle"

    def __len__(self) -> int:
        return len(self._times)

    @property
    def times_s(self) -> np.ndarray:
        """(n,) trajectory times of the frames, s (read-only)."""
        return self._times

    @property
    def world_from_camera(self) -> np.ndarray:
        """(n, 4, 4) true camera pose of every frame, mm (read-only)."""
        return self._poses

    @property
    def t0_ns(self) -> int | None:
        """Host time of session time 0 of the latest run (None before the first)."""
        return self._t0_ns

    @property
    def status(self) -> str:
        """'idle', 'streaming', 'ended', 'closed'."""
        return self._status

    def counters(self) -> dict:
        return {"frames": self.frames, "dropped": self.dropped, "errors": self.errors, "status": self._status,
                "last_error": self.last_error}

    # ------------------------------------------------------------------ Source protocol
    def __enter__(self) -> "SimulatedEndoscopeSource":
        self._stop.clear()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """End a running iteration at its next frame (thread-safe)."""
        self._stop.set()
        if self._status == "streaming":
            self._status = "closed"

    def __iter__(self) -> Iterator[VideoFrame]:
        for frame, _truth in self.iter_with_truth():
            yield frame

    def iter_with_truth(self) -> Iterator[tuple[VideoFrame, object]]:
        """Yield `(VideoFrame, TwinFrame)`: each frame with its ground truth (pose, depth, ids)."""
        self._stop.clear()
        t0 = now_ns() if (self.realtime or self.t0_ns_fixed is None) else self.t0_ns_fixed
        self._t0_ns = t0
        self._status = "streaming"
        for k in range(len(self._times)):
            if self._stop.is_set():
                return
            t_ns = t0 + int(round((float(self._times[k]) - self.start_s) * 1e9))
            try:
                truth = self.scene.render(self._poses[k], frame_index=k, styles=(self.style,))
                image = truth.rgb[self.style]
            except Exception as exc:  # never raise while streaming: count, log, skip
                self.errors += 1
                self.dropped += 1
                self.last_error = f"frame {k}: render failed: {type(exc).__name__}: {exc}"
                logger.warning("simulated endoscope: %s", self.last_error)
                continue
            if self.realtime:
                wait = (t_ns - now_ns()) / 1e9
                if wait > 0 and self._stop.wait(wait):
                    return
            self.frames += 1
            yield VideoFrame(t_ns=t_ns, frame_number=k, image=image,
                             device_time_s=float(self._times[k]) - self.start_s), truth
        self._status = "ended"
