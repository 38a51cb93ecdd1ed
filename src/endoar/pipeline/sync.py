"""Pose at a frame's time: a ring of recent tracker samples, SLERP interpolation, latency compensation.

Time model
----------
A tracker sample is stamped `t_ns` on the host's monotonic clock when it *arrives*; the tracker
reports poses `latency_ns` late, so the sample measured the pose at `t_ns - latency_ns` (the EM
simulator's convention, `devices.em`). `PoseBuffer.pose_at(t_frame_ns, latency_ns)` re-times every
sample to its measurement time `t_ns - latency_ns` and interpolates at the frame's acquisition time
`t_frame_ns`: SLERP for the rotation, linear for the translation (`R0 exp(a log(R0^T R1))`,
`t0 + a (t1 - t0)`, a in [0, 1]). With `latency_ns = 0` the pose is `latency` old - the lag that
latency compensation removes. The latency comes from temporal calibration
(`calibration.temporal.estimate_time_offset`, see `latency_ns_from_offset`).

Validity (never a silent wrong pose)
------------------------------------
`SyncedPose.status` is

- `OK`: interpolated between two OK samples, or extrapolated (constant velocity) by at most
  `max_extrapolation_ms` past the newest (or before the oldest) OK sample, and the nearest OK sample
  is at most `stale_ms` away (`age_ms`);
- `STALE`: the nearest OK sample is more than `stale_ms` away, or the query lies more than
  `max_extrapolation_ms` beyond the OK samples. The pose is then the nearest OK sample's (held, not
  extrapolated) so a display can say where the tool was; it must not be drawn as current;
- `INVALID`: the sample nearest to the query was flagged by the tracker (OUT_OF_VOLUME, DISTORTED):
  NaN pose;
- `MISSING`: no sample of the tool yet, or the nearest sample reports the tool MISSING: NaN pose.

`flags` says why (`"extrapolated"`, `"stale"`, `"extrapolation_limit"`, `"tracker_DISTORTED"`, ...).

Camera pose chain (thesis eq. 4.1 in our naming)
------------------------------------------------
The thesis writes ^w T_c = ^em T_s . (^c T_s)^-1 with ^em T_s the EM sensor in the EM (= virtual
world) frame and ^c T_s the hand-eye result (sensor relative to camera). In `<to>_from_<from>`
names: ^em T_s = `tracker_from_sensor`, ^c T_s = `camera_from_sensor`, so
(^c T_s)^-1 = `sensor_from_camera`, and with an explicit world frame (identity in the thesis, where
the virtual world is the EM frame; `inv(em_from_model)` to work in the CT/model frame):

    world_from_camera = world_from_tracker @ tracker_from_sensor @ sensor_from_camera

(`camera_pose_chain`). Association of two sampled streams by nearest timestamp is
`match_nearest` (evo's `sync.matching_time_indices`).
"""

from __future__ import annotations

import enum
import logging
import threading
from dataclasses import dataclass

import numpy as np

from endoar.checks import check_shape
from endoar.errors import ShapeError
from endoar.geometry.so3 import exp_so3_one, log_so3
from endoar.geometry.transforms import check_transform
from endoar.streams.records import ToolPose, ToolStatus, TrackingSample
from endoar.streams.synced import SyncedPose, SyncStatus

__all__ = [
    "SyncStatus",
    "SyncedPose",
    "PoseBuffer",
    "match_nearest",
    "camera_pose_chain",
    "latency_ns_from_offset",
]

logger = logging.getLogger(__name__)

_STATUS_CODES = {ToolStatus.OK: 0, ToolStatus.MISSING: 1, ToolStatus.OUT_OF_VOLUME: 2, ToolStatus.DISTORTED: 3,
                 ToolStatus.INVALID: 4}
_CODE_STATUS = {v: k for k, v in _STATUS_CODES.items()}


def _blend(pose0: np.ndarray, pose1: np.ndarray, alpha: float) -> np.ndarray:
    """R0 exp(alpha log(R0^T R1)), t0 + alpha (t1 - t0): SLERP for alpha in [0, 1], constant velocity beyond.

    `endoar.geometry.so3`'s hand-written Rodrigues (log/exp) rather than scipy's Rotation: ~15x faster per call here
    (scipy 1.17's per-call overhead is ~0.4 ms per interpolation), and equal to scipy's Slerp
    to 1e-12 rad (tests).
    """
    r0 = pose0[:3, :3]
    delta = log_so3(r0.T @ pose1[:3, :3])
    out = np.eye(4)
    out[:3, :3] = r0 @ exp_so3_one(alpha * delta)
    out[:3, 3] = pose0[:3, 3] + alpha * (pose1[:3, 3] - pose0[:3, 3])
    return out


class PoseBuffer:
    """A bounded ring of one tool's recent tracker samples; poses at any recent time.

    Thread-safe: one producer (`add`) and any number of readers (`pose_at`).

    Args:
        tool: the tool name in `TrackingSample.tools`.
        capacity: samples kept (oldest dropped), >= 2. 256 at 40 Hz is 6.4 s of history.
        stale_ms: a pose whose nearest OK sample is farther than this is STALE, ms (> 0).
        max_extrapolation_ms: at most this far past the OK samples is extrapolated, ms (>= 0).
        world_from_tracker: (4, 4) float64, mm; identity (the thesis's world = EM frame) by default.

    Raises:
        ValueError: bad capacity or thresholds. FrameError: `world_from_tracker` not rigid.
    """

    def __init__(self, tool: str, capacity: int = 256, *, stale_ms: float = 100.0,
                 max_extrapolation_ms: float = 50.0, world_from_tracker=None) -> None:
        if int(capacity) != capacity or capacity < 2:
            raise ValueError(f"capacity: expected an integer >= 2, got {capacity!r}")
        if not stale_ms > 0:
            raise ValueError(f"stale_ms: expected > 0 ms, got {stale_ms}")
        if not max_extrapolation_ms >= 0:
            raise ValueError(f"max_extrapolation_ms: expected >= 0 ms, got {max_extrapolation_ms}")
        self.tool = str(tool)
        self.capacity = int(capacity)
        self.stale_ms = float(stale_ms)
        self.max_extrapolation_ms = float(max_extrapolation_ms)
        self.world_from_tracker = (np.eye(4) if world_from_tracker is None
                                   else check_transform(world_from_tracker, "world_from_tracker").copy())
        self._t = np.zeros(self.capacity, dtype=np.int64)
        self._pose = np.full((self.capacity, 4, 4), np.nan)
        self._code = np.zeros(self.capacity, dtype=np.int8)
        self._quality = np.full(self.capacity, np.nan)
        self._head = 0  # next write index
        self._n = 0
        self._n_added = 0
        self._n_rejected = 0
        self._cond = threading.Condition(threading.Lock())

    def __len__(self) -> int:
        with self._cond:
            return self._n

    def __repr__(self) -> str:
        return f"PoseBuffer({self.tool!r}, n={self._n}/{self.capacity}, stale_ms={self.stale_ms})"

    @property
    def n_added(self) -> int:
        """Samples accepted so far (including those since overwritten)."""
        return self._n_added

    @property
    def n_rejected(self) -> int:
        """Samples refused because their time was not after the newest one (out of order, duplicates)."""
        return self._n_rejected

    # ------------------------------------------------------------------ writing
    def add(self, sample: TrackingSample) -> bool:
        """Append the tool's pose from a tracker sample.

        Returns:
            False (nothing stored) if the sample does not list this tool (e.g. another tracker's
            sample) or is not newer than the newest stored sample; True otherwise.
        """
        if self.tool not in sample.tools:
            return False
        tp = sample.tools[self.tool]  # a ToolPose: already validated (NaN -> MISSING, not rigid -> INVALID)
        return self._store(int(sample.t_ns), tp.tracker_from_tool, tp.status, tp.quality)

    def add_pose(self, t_ns: int, tracker_from_tool, status: ToolStatus = ToolStatus.OK,
                 quality: float = float("nan")) -> bool:
        """Append one pose (see `add`).

        Args:
            t_ns: arrival stamp, host monotonic ns.
            tracker_from_tool: (4, 4) float64, mm (NaN allowed for non-OK status).
            status: the tracker's ToolStatus; an OK status with a non-finite pose is stored as MISSING, a matrix
                that is not rigid as INVALID (`ToolPose`).
            quality: the tracker's quality indicator.
        """
        pose = check_shape(tracker_from_tool, "4 4", name="tracker_from_tool", finite=False)
        status = ToolPose(pose, status).status  # the one validation: NaN -> MISSING, not rigid -> INVALID
        return self._store(int(t_ns), pose, status, quality)

    def _store(self, t: int, pose: np.ndarray, status: ToolStatus, quality: float) -> bool:
        with self._cond:
            if self._n and t <= self._t[(self._head - 1) % self.capacity]:
                self._n_rejected += 1
                logger.debug("PoseBuffer %s: sample at %d ns not after the newest, ignored", self.tool, t)
                return False
            i = self._head
            self._t[i] = t
            self._pose[i] = pose
            self._code[i] = _STATUS_CODES[status]
            self._quality[i] = float(quality)
            self._head = (i + 1) % self.capacity
            self._n = min(self._n + 1, self.capacity)
            self._n_added += 1
            self._cond.notify_all()
        return True

    # ------------------------------------------------------------------ reading
    def snapshot(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The stored samples in time order: (t_ns (n,) int64, tracker_from_tool (n, 4, 4), status codes, quality)."""
        with self._cond:
            idx = (self._head - self._n + np.arange(self._n)) % self.capacity
            return self._t[idx].copy(), self._pose[idx].copy(), self._code[idx].copy(), self._quality[idx].copy()

    def latest_t_ns(self) -> int | None:
        """Arrival stamp of the newest sample, or None."""
        with self._cond:
            return int(self._t[(self._head - 1) % self.capacity]) if self._n else None

    def wait_until(self, t_ns: int, timeout_s: float) -> bool:
        """Wait until a sample stamped at or after `t_ns` is stored, at most `timeout_s` seconds.

        Lets a pipeline wait for the tracker sample that brackets a frame (its stamp is the frame
        time + latency) instead of extrapolating. Returns whether such a sample is there.
        """
        t = int(t_ns)

        def have() -> bool:
            return self._n > 0 and self._t[(self._head - 1) % self.capacity] >= t

        with self._cond:
            if not have() and timeout_s > 0:
                self._cond.wait_for(have, timeout_s)
            return have()

    def pose_at(self, t_ns: int, latency_ns: int = 0) -> SyncedPose:
        """The tool's pose at time `t_ns`, compensating a tracker latency (module docstring).

        Args:
            t_ns: query time (a video frame's acquisition time), host monotonic ns.
            latency_ns: how late the tracker reports: samples are re-timed to `t_ns - latency_ns`, ns.

        Returns:
            SyncedPose with `world_from_tool = world_from_tracker @ tracker_from_tool(t)`.
        """
        tq = int(t_ns)
        lat = int(latency_ns)
        times, poses, codes, quality = self.snapshot()
        nan_pose = np.full((4, 4), np.nan)

        def result(pose, status, age_ms, flags, q=float("nan")) -> SyncedPose:
            wpose = self.world_from_tracker @ pose if np.all(np.isfinite(pose)) else nan_pose
            return SyncedPose(self.tool, tq, wpose, status, float(age_ms), tuple(flags), float(q), lat)

        if len(times) == 0:
            return result(nan_pose, SyncStatus.MISSING, np.inf, ("no_samples",))
        meas = times - lat  # measurement times
        ok = codes == _STATUS_CODES[ToolStatus.OK]
        # The tracker's word on the nearest sample (any status) comes first.
        dist_all = np.abs(meas - tq)
        i_near = int(np.argmin(dist_all))
        ok_idx = np.flatnonzero(ok)
        age_ms = float(np.min(np.abs(meas[ok_idx] - tq))) / 1e6 if len(ok_idx) else np.inf
        if not ok[i_near]:
            status_t = _CODE_STATUS[int(codes[i_near])]
            sync_status = SyncStatus.MISSING if status_t is ToolStatus.MISSING else SyncStatus.INVALID
            return result(nan_pose, sync_status, age_ms, (f"tracker_{status_t.value}",), quality[i_near])
        t_ok, p_ok, q_ok = meas[ok_idx], poses[ok_idx], quality[ok_idx]
        flags: list[str] = []
        j = int(np.searchsorted(t_ok, tq, side="right"))  # t_ok[j-1] <= tq < t_ok[j]
        if 0 < j < len(t_ok):
            t0, t1 = t_ok[j - 1], t_ok[j]
            pose = _blend(p_ok[j - 1], p_ok[j], (tq - t0) / (t1 - t0))
            q = q_ok[j - 1] if tq - t0 <= t1 - tq else q_ok[j]
        else:
            end = len(t_ok) - 1 if j == len(t_ok) else 0
            beyond_ms = abs(tq - t_ok[end]) / 1e6
            q = q_ok[end]
            if beyond_ms == 0.0:
                pose = p_ok[end]
            elif beyond_ms > self.max_extrapolation_ms:
                flags.append("extrapolation_limit")
                flags.append("stale")
                return result(p_ok[end], SyncStatus.STALE, age_ms, flags, q)
            elif len(t_ok) < 2:
                flags.append("held")  # one sample: no velocity to extrapolate with
                pose = p_ok[end]
            else:
                a, b = (end - 1, end) if end else (0, 1)
                pose = _blend(p_ok[a], p_ok[b], (tq - t_ok[a]) / (t_ok[b] - t_ok[a]))
                flags.append("extrapolated")
        if age_ms > self.stale_ms:
            flags.append("stale")
            return result(pose, SyncStatus.STALE, age_ms, flags, q)
        return result(pose, SyncStatus.OK, age_ms, flags, q)


def match_nearest(times_a, times_b, max_diff) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-timestamp association of two streams (evo `sync.matching_time_indices`).

    For each `times_a[i]`, the nearest `times_b[j]`; the pair is kept when `|a - b| <= max_diff`.
    Like evo, a b sample may serve several a samples.

    Args:
        times_a: (N,) stamps (any unit, any order).
        times_b: (M,) stamps, same unit.
        max_diff: largest accepted difference, same unit (>= 0).

    Returns:
        (idx_a, idx_b): (K,) int64 index arrays, idx_a increasing.

    >>> match_nearest([0, 10, 20, 30], [1, 19, 50], 2)
    (array([0, 2]), array([0, 1]))
    """
    a = check_shape(times_a, "N", name="times_a")
    b = check_shape(times_b, "M", name="times_b")
    if not max_diff >= 0:
        raise ShapeError(f"max_diff: expected >= 0, got {max_diff}")
    if len(a) == 0 or len(b) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    order = np.argsort(b, kind="stable")
    bs = b[order]
    k = np.searchsorted(bs, a)
    lo = np.clip(k - 1, 0, len(bs) - 1)
    hi = np.clip(k, 0, len(bs) - 1)
    pick = np.where(np.abs(bs[hi] - a) < np.abs(a - bs[lo]), hi, lo)
    keep = np.abs(bs[pick] - a) <= max_diff
    return np.flatnonzero(keep).astype(np.int64), order[pick[keep]].astype(np.int64)


def camera_pose_chain(tracker_from_sensor, sensor_from_camera, world_from_tracker=None) -> np.ndarray:
    """Thesis eq. 4.1: world_from_camera = world_from_tracker @ tracker_from_sensor @ sensor_from_camera.

    Args:
        tracker_from_sensor: (..., 4, 4) float64, mm: the EM sensor in the tracker frame (^em T_s).
        sensor_from_camera: (4, 4) float64, mm: the inverse hand-eye result ((^c T_s)^-1).
        world_from_tracker: (4, 4) float64, mm; identity by default (the thesis's world = EM frame).

    Returns:
        (..., 4, 4) world_from_camera.
    """
    ts = check_shape(tracker_from_sensor, "... 4 4", name="tracker_from_sensor", finite=False)
    sc = check_transform(sensor_from_camera, "sensor_from_camera")
    wt = np.eye(4) if world_from_tracker is None else check_transform(world_from_tracker, "world_from_tracker")
    return wt @ ts @ sc


def latency_ns_from_offset(offset_s: float) -> int:
    """Tracker latency from a temporal calibration with the tracker as the *moving* stream.

    `estimate_time_offset(reference=video-derived poses, moving=tracker poses)` returns `offset_s`
    with `tracker_time + offset_s = video_time`; a tracker that reports `L` late stamps an event
    `L` after the video, so `offset_s = -L` and the latency is `-offset_s`.

    Args:
        offset_s: `TimeOffset.offset_s` (or the TimeOffset itself), s.

    Returns:
        latency in ns (may be negative if the tracker is the faster stream).
    """
    off = getattr(offset_s, "offset_s", offset_s)
    return int(round(-float(off) * 1e9))
