"""Pointer-based fiducial acquisition (thesis 4.3.1 step III): dwell detection on a tracked pointer stream.

The surgeon touches each landmark with the pivot-calibrated pointer and holds still. Expressed in the
patient reference tool's frame (so patient/field-generator motion cancels), the tip traces paths between
landmarks and rests on each for a moment. A *dwell* is a run of valid samples of at least `min_dwell_s`
whose tip positions all lie within `max_spread_mm` of their median; each dwell's trimmed mean is one
fiducial. Dwells are returned in time order, which is the order the landmarks were touched.

    tip_reference = inv(tracker_from_reference) @ tracker_from_pointer @ tip_in_pointer
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from endoar.checks import check_shape
from endoar.errors import RegistrationError, ShapeError

logger = logging.getLogger(__name__)

__all__ = ["Dwell", "tip_in_reference", "detect_dwells", "require_dwell_count"]


@dataclass(frozen=True)
class Dwell:
    """One resting moment of the pointer tip.

    Attributes:
        position_mm: (3,) trimmed-mean tip position, reference-tool frame, mm.
        start_s, end_s: time span, s.
        n_samples: valid samples averaged.
        spread_mm: RMS distance of the samples from `position_mm` (a per-fiducial FLE estimate).
    """

    position_mm: np.ndarray
    start_s: float
    end_s: float
    n_samples: int
    spread_mm: float

    def to_dict(self) -> dict:
        return {"position_mm": self.position_mm.tolist(), "start_s": self.start_s, "end_s": self.end_s,
                "n_samples": self.n_samples, "spread_mm": self.spread_mm}


def tip_in_reference(tracker_from_pointer, tracker_from_reference, tip_in_pointer_mm) -> np.ndarray:
    """Tip positions in the reference tool's frame.

    Args:
        tracker_from_pointer: (N, 4, 4), mm; NaN rows allowed (missing samples give NaN).
        tracker_from_reference: (N, 4, 4), mm, or None for the tracker frame itself.
        tip_in_pointer_mm: (3,) pivot-calibrated tip offset.

    Returns:
        (N, 3) tip positions, NaN where either tool was missing.
    """
    ptr = check_shape(tracker_from_pointer, "N 4 4", name="tracker_from_pointer", finite=False)
    tip = check_shape(tip_in_pointer_mm, "3", name="tip_in_pointer_mm")
    tip_tracker = np.einsum("nij,j->ni", ptr[:, :3, :3], tip) + ptr[:, :3, 3]
    if tracker_from_reference is None:
        return tip_tracker
    ref = check_shape(tracker_from_reference, "N 4 4", name="tracker_from_reference", finite=False)
    if len(ref) != len(ptr):
        raise ShapeError(f"tracker_from_reference has {len(ref)} samples but tracker_from_pointer has {len(ptr)}")
    delta = tip_tracker - ref[:, :3, 3]
    return np.einsum("nji,nj->ni", ref[:, :3, :3], delta)  # R^T (p - t)


def detect_dwells(
    times_s,
    tip_mm,
    *,
    min_dwell_s: float = 0.5,
    max_spread_mm: float = 1.0,
    trim_s: float = 0.1,
    min_separation_mm: float = 3.0,
    smooth_s: float = 0.25,
) -> list[Dwell]:
    """Find the moments the tip rests still.

    Args:
        times_s: (N,) increasing sample times, s.
        tip_mm: (N, 3) tip positions (reference frame), NaN for invalid samples (skipped, they do not end a dwell).
        min_dwell_s: shortest rest that counts.
        max_spread_mm: every sample of a dwell lies within this distance of the dwell's median.
        trim_s: drop this much at each end of a dwell before averaging (touch-down / lift-off).
        min_separation_mm: consecutive dwells closer than this are merged (the user paused twice on one landmark).
        smooth_s: the stillness test runs on a moving average over this window, so tracker noise (an EM
            tracker's ~0.5 mm jitter) does not break a dwell; the fiducial averages the raw samples.

    Returns:
        Dwells in time order.
    """
    t = check_shape(times_s, "N", name="times_s")
    p = check_shape(tip_mm, "N 3", name="tip_mm", finite=False)
    if len(t) != len(p):
        raise ShapeError(f"times_s has {len(t)} samples but tip_mm has {len(p)}")
    if len(t) > 1 and np.any(np.diff(t) < 0):
        raise ShapeError("times_s must be non-decreasing")
    valid = np.all(np.isfinite(p), axis=1)
    idx = np.flatnonzero(valid)
    t, p = t[idx], p[idx]
    q = _moving_average(t, p, smooth_s)
    dwells: list[Dwell] = []
    start = 0
    n = len(t)
    while start < n:
        # grow a window from `start` while all samples stay within max_spread of the running median
        end = start + 1
        while end < n:
            centre = np.median(q[start:end + 1], axis=0)
            if np.max(np.linalg.norm(q[start:end + 1] - centre, axis=1)) > max_spread_mm:
                break
            end += 1
        if t[end - 1] - t[start] >= min_dwell_s:
            keep = (t[start:end] >= t[start] + trim_s) & (t[start:end] <= t[end - 1] - trim_s)
            seg = p[start:end][keep] if keep.sum() >= 3 else p[start:end]
            centre = np.median(seg, axis=0)
            # trimmed mean: drop the farthest 10 % of samples from the median
            d = np.linalg.norm(seg - centre, axis=1)
            inl = seg[d <= np.quantile(d, 0.9)] if len(seg) >= 10 else seg
            pos = inl.mean(axis=0)
            spread = float(np.sqrt(np.mean(np.sum((seg - pos) ** 2, axis=1))))
            dwell = Dwell(pos, float(t[start]), float(t[end - 1]), int(len(seg)), spread)
            if dwells and np.linalg.norm(dwells[-1].position_mm - pos) < min_separation_mm:
                prev = dwells.pop()
                w0, w1 = prev.n_samples, dwell.n_samples
                merged = (prev.position_mm * w0 + pos * w1) / (w0 + w1)
                dwell = Dwell(merged, prev.start_s, dwell.end_s, w0 + w1, max(prev.spread_mm, spread))
            dwells.append(dwell)
            start = end
        else:
            start += 1
    logger.info("detected %d dwells in %d valid samples", len(dwells), n)
    return dwells


def _moving_average(t: np.ndarray, p: np.ndarray, window_s: float) -> np.ndarray:
    """Centred moving average over a time window (samples within +-window/2), (N, 3)."""
    if window_s <= 0 or len(t) < 3:
        return p
    csum = np.vstack([np.zeros((1, 3)), np.cumsum(p, axis=0)])
    lo = np.searchsorted(t, t - window_s / 2, side="left")
    hi = np.searchsorted(t, t + window_s / 2, side="right")
    return (csum[hi] - csum[lo]) / (hi - lo)[:, None]


def require_dwell_count(dwells: list[Dwell], n_expected: int) -> None:
    """Raise a RegistrationError when the dwells do not match the model landmarks one to one."""
    if len(dwells) != n_expected:
        spans = ", ".join(f"{d.start_s:.1f}-{d.end_s:.1f}s" for d in dwells)
        raise RegistrationError(
            f"found {len(dwells)} dwells ({spans}) but the model has {n_expected} landmarks; "
            "touch each landmark once, in the model's order, and hold still >= min_dwell_s"
        )
