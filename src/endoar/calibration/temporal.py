"""Time offset between two pose streams (e.g. EM tracker vs. video-derived camera poses).

Convention: `moving_time + offset_s = reference_time`, i.e. a motion event stamped `t` in the moving stream is
stamped `t + offset_s` in the reference stream. Shift the moving stream's stamps by `+offset_s` to align it.

Method (cross-correlation of motion-speed profiles, frame-independent in rotation):
    1. Per stream, speeds between consecutive samples at the interval mid-times: translational speed
       `|t_{k+1} - t_k| / dt` (mm/s) and angular speed `angle(R_k^T R_{k+1}) / dt` (rad/s). The angular speed is
       the same for any two rigidly attached bodies and for inverted poses (camera_from_pattern vs.
       tracker_from_sensor), the translational speed only when both streams track nearly the same point.
    2. Both speed series are smoothed with the same Gaussian (std `smooth_s`, default two sample intervals of
       the slower stream). Without it, linear interpolation of white measurement noise averages more at
       half-sample lags than at whole-sample lags, which biases the peak (4 ms at 40 Hz with 0.1 mm noise in
       seeded tests); one symmetric kernel on both streams does not move the peak.
    3. The reference speeds are resampled on a uniform grid (`resample_hz`, default: the faster native rate)
       over the reference span; for a candidate offset `tau`, the moving speeds are interpolated at
       `grid - tau` (linear), keeping grid points inside the moving span.
    4. Score(tau) = mean over the channels used of the Pearson correlation on that overlap
       (normalised cross-correlation); channels whose speed does not vary (no motion) are left out. Lags on
       the grid within +-`max_offset_s` are scored, offsets whose overlap is below half the shorter stream
       are not considered.
    5. The best lag is refined to sub-sample resolution by parabolic interpolation of the three scores
       around the peak, then by a bounded (Brent / golden-section) maximisation of the continuous score
       within one grid step of it.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.optimize import minimize_scalar

from endoar.checks import check_shape
from endoar.errors import CalibrationError, ShapeError
from endoar.geometry.transforms import rotation_angle

__all__ = ["TimeOffset", "estimate_time_offset", "speed_profile"]

logger = logging.getLogger(__name__)

_MIN_SAMPLES = 8
_MIN_OVERLAP_FRACTION = 0.5


@dataclass(frozen=True)
class TimeOffset:
    """Estimated time offset between two streams (`moving_time + offset_s = reference_time`).

    Attributes:
        offset_s: offset, s.
        correlation: normalised cross-correlation at the offset, in [-1, 1] (mean over channels).
        channels: speed channels used, from ("translation", "rotation").
        resample_hz: rate of the common grid, Hz.
        smooth_s: std of the Gaussian applied to both speed series, s.
        overlap_s: duration of the overlap at the offset, s.
        lags_s: (K,) grid lags scored, s.
        scores: (K,) correlation at each lag (NaN where the overlap was too short).
    """

    offset_s: float
    correlation: float
    channels: tuple[str, ...]
    resample_hz: float
    smooth_s: float
    overlap_s: float
    lags_s: np.ndarray
    scores: np.ndarray

    def to_dict(self) -> dict:
        """JSON-ready plain lists and floats (NaN scores become None)."""
        return {
            "offset_s": float(self.offset_s),
            "correlation": float(self.correlation),
            "channels": list(self.channels),
            "resample_hz": float(self.resample_hz),
            "smooth_s": float(self.smooth_s),
            "overlap_s": float(self.overlap_s),
            "lags_s": [float(v) for v in self.lags_s],
            "scores": [None if not np.isfinite(v) else float(v) for v in self.scores],
        }


def speed_profile(times_s, poses) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Translational and angular speed between consecutive poses.

    Args:
        times_s: (N,) strictly increasing sample times, s.
        poses: (N, 4, 4) poses, mm.

    Returns:
        (mid_times_s (N-1,), translational speed (N-1,) mm/s, angular speed (N-1,) rad/s).

    Raises:
        ShapeError: mismatched lengths, fewer than 2 samples, or times not strictly increasing.
    """
    t = check_shape(times_s, "N", name="times_s")
    p = check_shape(poses, "N 4 4", name="poses")
    if len(t) != len(p):
        raise ShapeError(f"poses: expected {len(t)} poses, one per time stamp, got {len(p)}")
    if len(t) < 2:
        raise ShapeError(f"times_s: need >= 2 samples, got {len(t)}")
    dt = np.diff(t)
    if np.any(dt <= 0):
        k = int(np.flatnonzero(dt <= 0)[0])
        raise ShapeError(
            f"times_s: must be strictly increasing, got t[{k}] = {t[k]!r} >= t[{k + 1}] = {t[k + 1]!r}"
        )
    v = np.linalg.norm(np.diff(p[:, :3, 3], axis=0), axis=1) / dt
    rel = np.swapaxes(p[:-1, :3, :3], 1, 2) @ p[1:, :3, :3]
    w = rotation_angle(rel) / dt
    return 0.5 * (t[1:] + t[:-1]), v, w


def _pearson(x: np.ndarray, y: np.ndarray) -> float:
    x = x - x.mean()
    y = y - y.mean()
    den = np.sqrt((x @ x) * (y @ y))
    return float(x @ y / den) if den > 0 else np.nan


def estimate_time_offset(
    reference_times_s,
    reference_poses,
    moving_times_s,
    moving_poses,
    *,
    max_offset_s: float = 1.0,
    resample_hz: float | None = None,
    smooth_s: float | None = None,
    use_rotation: bool = True,
    use_translation: bool = True,
    refine: bool = True,
    min_correlation: float = 0.3,
) -> TimeOffset:
    """Time offset that best aligns the motion of two pose streams (see the module doc).

    Args:
        reference_times_s: (N,) strictly increasing stamps of the reference stream, s.
        reference_poses: (N, 4, 4) reference poses, mm.
        moving_times_s: (M,) strictly increasing stamps of the moving stream, s.
        moving_poses: (M, 4, 4) moving poses, mm.
        max_offset_s: search range +-max_offset_s, s.
        resample_hz: common grid rate, Hz (default: the faster of the two median native rates).
        smooth_s: std of the Gaussian smoothing of both speed series, s (default: 2 median sample
            intervals of the slower stream; 0 disables it).
        use_rotation: use the angular-speed channel.
        use_translation: use the translational-speed channel.
        refine: bounded continuous refinement after the parabolic interpolation.
        min_correlation: a peak correlation below this raises (no common motion, e.g. a static sensor whose
            speed is only noise).

    Returns:
        TimeOffset with `moving_time + offset_s = reference_time`.

    Raises:
        ShapeError: mismatched lengths or times not strictly increasing.
        CalibrationError: streams too short (< 8 samples, or shorter than needed for the search range),
            no motion in the selected channels, peak correlation below `min_correlation`, bad settings.
    """
    if not max_offset_s > 0:
        raise CalibrationError(f"max_offset_s: expected > 0, got {max_offset_s}")
    if not (use_rotation or use_translation):
        raise CalibrationError("use_rotation/use_translation: at least one channel must be used")
    streams = []
    for label, times, poses in (
        ("reference", reference_times_s, reference_poses),
        ("moving", moving_times_s, moving_poses),
    ):
        t = check_shape(times, "N", name=f"{label}_times_s")
        if len(t) < _MIN_SAMPLES:
            raise CalibrationError(f"{label}_times_s: need >= {_MIN_SAMPLES} samples, got {len(t)}")
        try:
            streams.append(speed_profile(t, poses))
        except ShapeError as err:
            raise ShapeError(f"{label} stream: {err}") from err
    (t_ref, v_ref, w_ref), (t_mov, v_mov, w_mov) = streams
    dt_ref, dt_mov = float(np.median(np.diff(t_ref))), float(np.median(np.diff(t_mov)))
    if smooth_s is None:
        smooth_s = 2.0 * max(dt_ref, dt_mov)
    if smooth_s < 0:
        raise CalibrationError(f"smooth_s: expected >= 0, got {smooth_s}")
    if smooth_s > 0:
        v_ref, w_ref = (gaussian_filter1d(s, smooth_s / dt_ref, mode="nearest") for s in (v_ref, w_ref))
        v_mov, w_mov = (gaussian_filter1d(s, smooth_s / dt_mov, mode="nearest") for s in (v_mov, w_mov))

    if resample_hz is None:
        resample_hz = 1.0 / min(dt_ref, dt_mov)
    if not resample_hz > 0:
        raise CalibrationError(f"resample_hz: expected > 0, got {resample_hz}")
    step = 1.0 / resample_hz
    grid = np.arange(t_ref[0], t_ref[-1] + 0.5 * step, step)
    grid = grid[grid <= t_ref[-1]]

    channels = []
    for name, use, ref, mov in (
        ("translation", use_translation, v_ref, v_mov),
        ("rotation", use_rotation, w_ref, w_mov),
    ):
        if not use:
            continue
        # "No motion": the speed does not vary beyond round-off (relative to its own level).
        flat = [np.std(s) <= 1e-9 * max(np.abs(s).max(), 1e-12) or np.abs(s).max() < 1e-12 for s in (ref, mov)]
        if any(flat):
            logger.debug("temporal: channel %s has no motion, left out", name)
            continue
        channels.append((name, np.interp(grid, t_ref, ref), mov))
    if not channels:
        raise CalibrationError(
            "reference_poses/moving_poses: no motion in the selected speed channels (speeds constant); "
            "move the tracked object to estimate a time offset"
        )

    min_overlap = _MIN_OVERLAP_FRACTION * min(t_ref[-1] - t_ref[0], t_mov[-1] - t_mov[0])

    def score(tau: float) -> tuple[float, float]:
        src = grid - tau  # moving-stream time of each grid point
        keep = (src >= t_mov[0]) & (src <= t_mov[-1])
        if keep.sum() < _MIN_SAMPLES:
            return np.nan, 0.0
        overlap = float(src[keep][-1] - src[keep][0])
        if overlap < min_overlap:
            return np.nan, overlap
        vals = [_pearson(ref_g[keep], np.interp(src[keep], t_mov, mov)) for _, ref_g, mov in channels]
        return float(np.mean(vals)), overlap

    n_lag = int(np.floor(max_offset_s / step + 1e-9))
    lags = np.arange(-n_lag, n_lag + 1) * step
    scores = np.array([score(tau)[0] for tau in lags])
    if not np.any(np.isfinite(scores)):
        raise CalibrationError(
            f"reference/moving streams: too short or not overlapping for max_offset_s={max_offset_s} "
            f"(reference {t_ref[0]:.3f}..{t_ref[-1]:.3f} s, moving {t_mov[0]:.3f}..{t_mov[-1]:.3f} s)"
        )
    k = int(np.nanargmax(scores))
    offset = float(lags[k])
    if 0 < k < len(lags) - 1 and np.all(np.isfinite(scores[k - 1 : k + 2])):
        y0, y1, y2 = scores[k - 1 : k + 2]
        den = y0 - 2.0 * y1 + y2
        if den < 0:
            offset += float(np.clip(0.5 * (y0 - y2) / den, -0.5, 0.5)) * step
    else:
        logger.warning("temporal: correlation peak at the edge of +-%.3f s; widen max_offset_s", max_offset_s)
    if refine:
        lo, hi = max(offset - step, -max_offset_s), min(offset + step, max_offset_s)
        best = minimize_scalar(
            lambda tau: -np.nan_to_num(score(tau)[0], nan=-2.0),
            bounds=(lo, hi),
            method="bounded",
            options={"xatol": 1e-6 * step},
        )
        if best.success and -best.fun >= np.nan_to_num(score(offset)[0], nan=-2.0):
            offset = float(best.x)
    corr, overlap = score(offset)
    if not corr >= min_correlation:
        raise CalibrationError(
            f"reference_poses/moving_poses: peak speed correlation {corr:.3f} < min_correlation={min_correlation} "
            f"(at offset {offset:.4f} s): the streams share no clear motion"
        )
    if corr < 0.7:
        logger.warning("temporal: weak correlation %.2f at offset %.4f s: result may be unreliable", corr, offset)
    return TimeOffset(
        offset_s=offset,
        correlation=float(corr),
        channels=tuple(name for name, _, _ in channels),
        resample_hz=float(resample_hz),
        smooth_s=float(smooth_s),
        overlap_s=overlap,
        lags_s=lags,
        scores=scores,
    )
