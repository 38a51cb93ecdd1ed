"""Metric depth scale from EM-tracked motion, live (thesis section 4.4.1: "an external tracking device [could
calibrate] the scaling factor").

The depth network keeps the shape of the depth map on unseen anatomy but not its metric scale (on
auto-exposed frames it can be off by 20-70 %). `MotionScale` learns the one factor s (metric = s * predicted)
from the chain's own tracked poses, inference by inference:

* each depth inference with an OK pose goes into a small bounded buffer (at most one every `keep_every_s`,
  `buffer_len` entries: never an unbounded list);
* at most every `min_interval_s` (the estimate costs ~0.2-0.4 s of CPU at 128 x 128), a recent buffered
  inference (the newest one at least `smooth_s` old) is paired with the older buffered one whose camera moved
  most (translation >= `min_baseline_mm`, at most `max_baseline_mm`, at most `max_age_s` apart; translation
  only: a pure rotation carries no scale), and `endoar.depth.temporal.estimate_scale_from_motion` aligns the
  two *raw* predictions with the tracked motion `prev_from_curr = inv(world_from_prev) @ world_from_curr`;
* the tracked camera positions of the pair are smoothed first: a local linear fit in time of the positions of
  all OK inferences within +-`smooth_s` (a bounded track of positions). Why: the per-sample EM noise
  (0.1-0.6 mm on the twin) over a 2 mm baseline biases s *upwards* (errors in the motion: a smaller
  effective translation, t / s, explains inconsistent maps best) - by 30-50 % on the twin with the raw
  poses, a few % with the fit. The rotation is used as tracked (its noise barely moves s). This is why
  the pair is `smooth_s` old: its pose has neighbours on both sides;
* the well-determined estimates (`ScaleEstimate.well_determined`, not at the search bounds) of the last
  `window` pairs give a robust running estimate: the median of log s, its spread 1.4826 MAD of log s (~ the
  relative spread);
* it is *determined* once `min_estimates` such estimates agree within `max_spread`; until then the applied
  scale is 1 (the depth is left as the network gave it, and `DepthScale.determined` says so); once
  determined, the applied scale follows the running estimate (and is held if the spread grows later).

Measured (twin, `ar stability --path fused`, 128 x 128): the fused network's pairs are *not* well determined
(pair standard error ~10 %, 10-25 % of the pixels agree within 5 % after the motion, median disagreement
~15 %: its frame-to-frame depth is not rigidly consistent), so the gate keeps the depth unscaled (the result
equals metric_scale "none"); accepting those pairs anyway (max_rel_std 0.2) gave a scale of 1.27-1.61 where
the true one at the sphere was 0.82-0.86, and a 3-5x larger depth error. On consistent depth (the oracle
times 0.6) it finds 1 / 0.6 within a few % (tests/pipeline/test_motion_scale.py).

Only the poses the chain synced from its tracker enter (`DepthEstimate.world_from_camera`: the calibrated
hand-eye, the tracker's noise and latency) - never a twin's truth. State is explicit (`state`, `reset()`).
"""

from __future__ import annotations

import collections
import logging
import math
from dataclasses import dataclass

import numpy as np

from endoar.depth.temporal import ScaleEstimate, estimate_scale_from_motion
from endoar.geometry.camera import CameraModel
from endoar.geometry.transforms import invert_transform

__all__ = ["METRIC_SCALES", "DepthScale", "MotionScale", "check_metric_scale", "metric_scale_name"]

logger = logging.getLogger(__name__)

#: How the chain makes the network's depth metric: "none" (as the network gives it), "motion" (`MotionScale`).
METRIC_SCALES = ("none", "motion")


@dataclass(frozen=True)
class DepthScale:
    """The metric scale state at one depth inference (`MotionScale.update`).

    Attributes:
        scale: the factor applied to this inference's depth (1.0 until determined).
        determined: the running estimate is well determined (else `scale` is 1, or the last determined one).
        estimate: the running robust estimate (median of the window), NaN before the first estimate.
        spread: 1.4826 MAD of log s over the window (~ relative spread), NaN with fewer than 2 estimates.
        n_estimates: well-determined estimates in the window.
        n_total: well-determined estimates since the start (or `reset`).
        n_attempts: pairs estimated since the start (well determined or not).
        last: the pair estimate made at this inference (None: none was made).
        baseline_mm: the camera translation of that pair, mm (NaN: none).
        mode: "motion".
    """

    scale: float = 1.0
    determined: bool = False
    estimate: float = math.nan
    spread: float = math.nan
    n_estimates: int = 0
    n_total: int = 0
    n_attempts: int = 0
    last: ScaleEstimate | None = None
    baseline_mm: float = math.nan
    mode: str = "motion"

    def to_dict(self) -> dict:
        fin = lambda x: float(x) if math.isfinite(x) else None  # noqa: E731
        return {"mode": self.mode, "scale": float(self.scale), "determined": bool(self.determined),
                "estimate": fin(self.estimate), "spread": fin(self.spread), "n_estimates": int(self.n_estimates),
                "n_total": int(self.n_total), "n_attempts": int(self.n_attempts),
                "last": None if self.last is None else self.last.to_dict(), "baseline_mm": fin(self.baseline_mm)}


class MotionScale:
    """Running metric scale of a depth network from pairs of inferences and the tracked motion (module doc).

    Args:
        camera: the depth camera (the maps' size).
        min_baseline_mm, max_baseline_mm: camera translation of a usable pair, mm.
        max_age_s: the partner is at most this much older, s.
        min_interval_s: at most one pair estimate per this much capture time, s (its CPU cost).
        smooth_s: half-width of the local linear fit of the tracked positions, s (0: the raw poses; the pair
            is then the newest inference).
        keep_every_s: at most one buffered inference per this much capture time, s.
        buffer_len: buffered inferences at most.
        window: well-determined estimates the running estimate is made of.
        min_estimates: estimates needed before the scale is applied.
        max_spread: largest spread (1.4826 MAD of log s) of a determined estimate.
        max_points, max_rel_std, scale_bounds, tau: `estimate_scale_from_motion` options.
        mask: optional (H, W) bool of usable pixels (e.g. away from the image border).
    """

    def __init__(self, camera: CameraModel, *, min_baseline_mm: float = 1.5, max_baseline_mm: float = 6.0,
                 max_age_s: float = 4.0, min_interval_s: float = 0.5, keep_every_s: float = 0.1,
                 smooth_s: float = 0.25, buffer_len: int = 48, window: int = 15, min_estimates: int = 3, max_spread: float = 0.1,
                 max_points: int = 2048, max_rel_std: float = 0.02, scale_bounds=(0.2, 5.0), tau: float = 0.05,
                 mask=None) -> None:
        if not isinstance(camera, CameraModel):
            raise ValueError(f"camera: expected a CameraModel, got {type(camera).__name__}")
        if not 0.0 < float(min_baseline_mm) < float(max_baseline_mm):
            raise ValueError(f"min_baseline_mm, max_baseline_mm: expected 0 < min < max, got "
                             f"{min_baseline_mm!r}, {max_baseline_mm!r}")
        if int(buffer_len) < 2 or int(window) < 1 or not 1 <= int(min_estimates) <= int(window):
            raise ValueError(f"buffer_len >= 2, window >= 1, 1 <= min_estimates <= window expected, got "
                             f"{buffer_len!r}, {window!r}, {min_estimates!r}")
        for name, v in (("max_age_s", max_age_s), ("min_interval_s", min_interval_s), ("smooth_s", smooth_s),
                        ("keep_every_s", keep_every_s), ("max_spread", max_spread)):
            if not (math.isfinite(float(v)) and float(v) >= 0):
                raise ValueError(f"{name}: expected a finite value >= 0, got {v!r}")
        lo, hi = (float(v) for v in scale_bounds)
        if not 0 < lo < 1 < hi:
            raise ValueError(f"scale_bounds: expected 0 < min < 1 < max, got {scale_bounds!r}")
        self.camera = camera
        self.min_baseline_mm, self.max_baseline_mm = float(min_baseline_mm), float(max_baseline_mm)
        self.max_age_ns = int(round(float(max_age_s) * 1e9))
        self.min_interval_ns = int(round(float(min_interval_s) * 1e9))
        self.keep_every_ns = int(round(float(keep_every_s) * 1e9))
        self.smooth_ns = int(round(float(smooth_s) * 1e9))
        self.min_estimates = int(min_estimates)
        self.max_spread = float(max_spread)
        self.scale_bounds = (lo, hi)
        self.options = dict(max_points=int(max_points), max_rel_std=float(max_rel_std), scale_bounds=(lo, hi),
                            tau=float(tau))
        self.mask = None if mask is None else np.asarray(mask, dtype=bool)
        if self.mask is not None and self.mask.shape != (camera.height, camera.width):
            raise ValueError(f"mask: expected shape {(camera.height, camera.width)}, got {self.mask.shape}")
        self._buffer: collections.deque = collections.deque(maxlen=int(buffer_len))  # (t_ns, depth, pose)
        self._logs: collections.deque = collections.deque(maxlen=int(window))
        self._track: collections.deque = collections.deque(maxlen=512)  # (t_ns, position (3,)) of OK inferences
        self.errors = 0
        self.reset()

    def reset(self) -> None:
        """Forget the buffer and the estimates (a new run, or new anatomy)."""
        self._buffer.clear()
        self._logs.clear()
        self._track.clear()
        self._applied = 1.0
        self._determined = False
        self._n_total = 0
        self._n_attempts = 0
        self._last_attempt_ns: int | None = None
        self._last_pair: tuple | None = None
        self._last_t_ns: int | None = None

    @property
    def buffer_len(self) -> int:
        """Inferences buffered now (at most `buffer_len` of the constructor)."""
        return len(self._buffer)

    @property
    def state(self) -> DepthScale:
        """The current scale state (no new estimate)."""
        return self._state(None, math.nan)

    def _state(self, last: ScaleEstimate | None, baseline_mm: float) -> DepthScale:
        logs = np.asarray(self._logs, dtype=np.float64)
        est = float(math.exp(np.median(logs))) if logs.size else math.nan
        spread = float(1.4826 * np.median(np.abs(logs - np.median(logs)))) if logs.size >= 2 else math.nan
        return DepthScale(scale=float(self._applied), determined=self._determined, estimate=est, spread=spread,
                          n_estimates=int(logs.size), n_total=self._n_total, n_attempts=self._n_attempts, last=last,
                          baseline_mm=float(baseline_mm))

    def _smoothed(self, t_ns: int, pose: np.ndarray) -> np.ndarray:
        """`pose` with its position replaced by the local linear fit of the track at `t_ns` (module doc)."""
        if self.smooth_ns <= 0 or not self._track:
            return pose
        ts = np.array([t for t, _ in self._track], dtype=np.float64)
        near = np.abs(ts - t_ns) <= self.smooth_ns
        before, after = int(np.sum(near & (ts < t_ns))), int(np.sum(near & (ts > t_ns)))
        if before < 2 or after < 2:
            return pose
        x = (ts[near] - t_ns) / 1e9
        pos = np.array([p for (t, p), k in zip(self._track, near) if k])
        design = np.stack([np.ones_like(x), x], axis=1)
        coef = np.linalg.lstsq(design, pos, rcond=None)[0]
        out = pose.copy()
        out[:3, 3] = coef[0]
        return out

    def _pair(self, t_ns: int):
        """(older entry, newer entry, their smoothed poses, baseline mm) of the pair to estimate, or None."""
        newer = None
        for entry in reversed(self._buffer):
            if t_ns - entry[0] >= self.smooth_ns:
                newer = entry
                break
        if newer is None:
            return None
        pose_new = self._smoothed(newer[0], newer[2])
        best = None
        for entry in self._buffer:
            t0 = entry[0]
            if newer[0] - t0 > self.max_age_ns or t0 >= newer[0]:
                continue
            pose_old = self._smoothed(t0, entry[2])
            b = float(np.linalg.norm(pose_new[:3, 3] - pose_old[:3, 3]))
            if self.min_baseline_mm <= b <= self.max_baseline_mm and (best is None or b > best[4]):
                best = (entry, newer, pose_old, pose_new, b)
        return best

    def update(self, depth_mm, world_from_camera, t_ns: int) -> DepthScale:
        """One new depth inference.

        Args:
            depth_mm: (H, W) the network's (unscaled) z-depth, mm, NaN invalid; kept by reference (do not
                modify it afterwards).
            world_from_camera: (4, 4) the chain's tracked camera pose of its frame, mm, or None (pose not OK:
                nothing is buffered or estimated).
            t_ns: capture time of its frame, ns.

        Returns:
            The `DepthScale` to apply to this inference.
        """
        t_ns = int(t_ns)
        if self._last_t_ns is not None and t_ns < self._last_t_ns:  # time went back: a new run
            self.reset()
        self._last_t_ns = t_ns
        if world_from_camera is None:
            return self._state(None, math.nan)
        pose = np.asarray(world_from_camera, dtype=np.float64)
        if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
            return self._state(None, math.nan)
        self._track.append((t_ns, pose[:3, 3].copy()))
        if not self._buffer or t_ns - self._buffer[-1][0] >= self.keep_every_ns:
            self._buffer.append((t_ns, depth_mm, pose.copy()))
        last, baseline = None, math.nan
        due = self._last_attempt_ns is None or t_ns - self._last_attempt_ns >= self.min_interval_ns
        pair = self._pair(t_ns) if due else None
        if pair is not None and (pair[0][0], pair[1][0]) != self._last_pair:
            old, new, pose_old, pose_new, baseline = pair
            self._last_attempt_ns, self._last_pair = t_ns, (old[0], new[0])
            self._n_attempts += 1
            try:
                last = estimate_scale_from_motion(old[1], new[1], self.camera, invert_transform(pose_old) @ pose_new,
                                                  self.mask, **self.options)
            except Exception as exc:  # a bad pair must not stop the depth
                self.errors += 1
                logger.debug("motion scale: pair estimate failed: %s: %s", type(exc).__name__, exc)
            if last is not None and self._usable(last):
                self._logs.append(math.log(last.scale))
                self._n_total += 1
                self._refresh()
        else:
            baseline = math.nan
        return self._state(last, baseline)

    def _usable(self, e: ScaleEstimate) -> bool:
        lo, hi = self.scale_bounds
        return bool(e.well_determined and math.isfinite(e.scale) and 1.02 * lo < e.scale < hi / 1.02)

    def _refresh(self) -> None:
        logs = np.asarray(self._logs, dtype=np.float64)
        if logs.size < self.min_estimates:
            return
        med = float(np.median(logs))
        spread = float(1.4826 * np.median(np.abs(logs - med))) if logs.size >= 2 else 0.0
        if spread <= self.max_spread:
            self._determined = True
            self._applied = math.exp(med)


def check_metric_scale(metric_scale) -> None:
    """Raise ValueError unless `metric_scale` is one of `METRIC_SCALES` or a `MotionScale`."""
    if not isinstance(metric_scale, MotionScale) and metric_scale not in METRIC_SCALES:
        raise ValueError(f"metric_scale: expected one of {list(METRIC_SCALES)} or a MotionScale, got {metric_scale!r}")


def metric_scale_name(metric_scale) -> str:
    """"none" / "motion" for an option or a `MotionScale` (what the chain reports)."""
    check_metric_scale(metric_scale)
    return metric_scale if isinstance(metric_scale, str) else "motion"
