"""Camera trajectories of the virtual endoscope through an airway, with exact ground-truth poses.

A `Trajectory` is a time series of `world_from_camera` poses (world = the anatomy's model frame, LPS,
mm; camera = OpenCV, z along the optical axis). Generators, all deterministic in their `seed`:

- `centreline_flythrough`: along a smooth, arclength-parametrised spline of the anatomy's centreline,
  at constant speed, looking ahead along the path (thesis section 4.2.1: frames "along a pre-defined
  pathway"); optional smooth seeded wobble of the position and view direction.
- `forward_backward`: back and forth along the centreline at constant speed (the thesis's stability
  test, section 4.3.2: ~3 mm/s, sampled at 50 Hz), ending where it started.
- `forward_backward_sway`: the same push-pull for a given duration, with a lateral sway of the camera
  across the path and an optional wander of the gaze about a target (motion across the view as well
  as along it: what makes a depth error visible as parallax).
- `look_around`: random positions along the centreline, view directions random within a cone about
  the path direction and a random roll: views a hand-held scope takes when the surgeon looks about.

Every generated camera centre lies inside the lumen with at least `margin_mm` of clearance to the wall
(checked with `Anatomy.clearance_mm` / `is_inside_lumen`). The image "up" (-y of the camera) follows
the patient's superior direction (+z of the model frame) as far as the view direction allows.

>>> import numpy as np
>>> traj = Trajectory(np.array([0.0, 1.0]), np.stack([np.eye(4), np.eye(4)]))
>>> traj.at(0.5).shape
(4, 4)
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.interpolate import splev, splprep
from scipy.spatial.transform import Rotation

from endoar.checks import check_shape
from endoar.errors import DataError, ShapeError
from endoar.geometry.transforms import check_transform, interpolate_transforms, make_transform

__all__ = [
    "Trajectory",
    "CentrelinePath",
    "camera_rotation_looking_along",
    "centreline_flythrough",
    "forward_backward",
    "forward_backward_sway",
    "look_around",
    "SUPERIOR",
]

logger = logging.getLogger(__name__)

#: The model frame's superior direction (LPS: +z), the default image "up".
SUPERIOR = np.array([0.0, 0.0, 1.0])


# ---------------------------------------------------------------------- the record
@dataclass(frozen=True, eq=False)
class Trajectory:
    """Camera poses at increasing times.

    Attributes:
        times_s: (N,) float64 strictly increasing time stamps, s. Read-only.
        world_from_camera: (N, 4, 4) float64 camera poses, mm, world = anatomy model frame. Read-only.
        meta: JSON-ready description of how it was made (generator name and settings).

    Raises (on construction):
        ShapeError: wrong shapes, N == 0, or times not strictly increasing.
        FrameError: a pose is not a rigid transform.
    """

    times_s: np.ndarray
    world_from_camera: np.ndarray
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        t = np.array(check_shape(self.times_s, "N", name="times_s"), copy=True)
        poses = np.array(check_transform(self.world_from_camera, name="world_from_camera"), copy=True)
        if poses.ndim != 3 or len(poses) != len(t):
            raise ShapeError(f"world_from_camera: expected shape ({len(t)}, 4, 4) to match times_s, got {poses.shape}")
        if len(t) == 0:
            raise ShapeError("times_s: expected at least one pose, got 0")
        if np.any(np.diff(t) <= 0):
            raise ShapeError(f"times_s: expected strictly increasing times, first bad step at index {int(np.argmax(np.diff(t) <= 0))}")
        t.setflags(write=False)
        poses.setflags(write=False)
        object.__setattr__(self, "times_s", t)
        object.__setattr__(self, "world_from_camera", poses)
        object.__setattr__(self, "meta", dict(self.meta))

    def __len__(self) -> int:
        return len(self.times_s)

    # ------------------------------------------------------------------ derived quantities
    @property
    def positions_mm(self) -> np.ndarray:
        """(N, 3) camera centres in the world frame, mm."""
        return self.world_from_camera[:, :3, 3].copy()

    @property
    def optical_axes(self) -> np.ndarray:
        """(N, 3) unit view directions (camera +z) in the world frame."""
        return self.world_from_camera[:, :3, 2].copy()

    @property
    def duration_s(self) -> float:
        return float(self.times_s[-1] - self.times_s[0])

    @property
    def rate_hz(self) -> float:
        """Median sampling rate, Hz (NaN for a single pose)."""
        if len(self) < 2:
            return float("nan")
        return float(1.0 / np.median(np.diff(self.times_s)))

    def speeds_mm_s(self) -> np.ndarray:
        """(N - 1,) camera-centre speed between consecutive poses, mm/s."""
        steps = np.linalg.norm(np.diff(self.world_from_camera[:, :3, 3], axis=0), axis=1)
        return steps / np.diff(self.times_s)

    @property
    def path_length_mm(self) -> float:
        return float(np.sum(np.linalg.norm(np.diff(self.world_from_camera[:, :3, 3], axis=0), axis=1)))

    def at(self, t_s) -> np.ndarray:
        """Pose at time(s) `t_s` by SLERP (rotation) and linear interpolation (translation).

        Args:
            t_s: scalar or (M,) times inside [times_s[0], times_s[-1]], s.

        Returns:
            (4, 4) for a scalar, else (M, 4, 4).

        Raises:
            ShapeError: a time outside the trajectory's range.
        """
        scalar = np.ndim(t_s) == 0
        q = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        if len(self) == 1:
            if np.any(q != self.times_s[0]):
                raise ShapeError(f"t_s: single-pose trajectory is defined at {self.times_s[0]} s only, got {q.tolist()}")
            out = np.repeat(self.world_from_camera, len(q), axis=0)
        else:
            out = interpolate_transforms(self.times_s, self.world_from_camera, q)
        return out[0] if scalar else out

    def concatenate(self, other: "Trajectory", gap_s: float | None = None) -> "Trajectory":
        """This trajectory followed by `other`, shifted in time to start `gap_s` after this one ends.

        Args:
            other: the trajectory to append.
            gap_s: time between this one's last and other's first pose (default: this one's median step).
        """
        if gap_s is None:
            gap_s = 1.0 / self.rate_hz if len(self) > 1 else (1.0 / other.rate_hz if len(other) > 1 else 1.0)
        shift = self.times_s[-1] + float(gap_s) - other.times_s[0]
        meta = {"generator": "concatenate", "parts": [self.meta, other.meta], "lengths": [len(self), len(other)]}
        return Trajectory(
            np.concatenate([self.times_s, other.times_s + shift]),
            np.concatenate([self.world_from_camera, other.world_from_camera]),
            meta=meta,
        )

    # ------------------------------------------------------------------ i/o
    def to_tum(self, path) -> Path:
        """Write as a TUM trajectory `t x y z qx qy qz qw` (mm, quat_xyzw). Returns the path."""
        from endoar.io.text import write_tum

        write_tum(path, self.times_s, self.world_from_camera)
        return Path(path)

    @classmethod
    def from_tum(cls, path) -> "Trajectory":
        """Read a TUM trajectory written by `to_tum` (mm, quat_xyzw).

        Raises:
            DataError: missing or malformed file.
        """
        from endoar.io.text import read_tum

        times, poses = read_tum(path)
        try:
            return cls(times, poses, meta={"source": str(path)})
        except ValueError as exc:
            raise DataError(f"{path}: not a valid trajectory: {exc}") from None

    def to_dict(self) -> dict:
        """JSON-ready: times, poses, and summary numbers."""
        return {
            "times_s": self.times_s.tolist(),
            "world_from_camera": self.world_from_camera.tolist(),
            "n_poses": len(self),
            "duration_s": self.duration_s,
            "rate_hz": self.rate_hz,
            "path_length_mm": self.path_length_mm,
            "meta": self.meta,
        }


# ---------------------------------------------------------------------- orientation
def camera_rotation_looking_along(forward, up=SUPERIOR, previous_down=None) -> np.ndarray:
    """Rotation `world_from_camera[:3, :3]` whose optical axis is `forward` and image up is `up`.

    Camera axes (OpenCV): z = forward; y (image down) = -(up projected orthogonally to z); x = y x z.
    Where `forward` is (nearly) parallel to `up`, the previous frame's down axis (or any
    perpendicular) is used instead.

    Args:
        forward: (3,) view direction in the world frame (any length > 0).
        up: (3,) preferred image-up direction in the world frame.
        previous_down: (3,) fallback image-down direction.

    Returns:
        (3, 3) float64 rotation, columns = camera x, y, z axes in the world frame.
    """
    z = np.asarray(forward, dtype=np.float64)
    norm = np.linalg.norm(z)
    if not norm > 0:
        raise ShapeError(f"forward: expected a non-zero direction, got {z.tolist()}")
    z = z / norm
    down = -np.asarray(up, dtype=np.float64)
    y = down - np.dot(down, z) * z
    if np.linalg.norm(y) < 1e-3:
        cand = previous_down if previous_down is not None else np.array([0.0, 1.0, 0.0])
        y = cand - np.dot(cand, z) * z
        if np.linalg.norm(y) < 1e-6:
            y = np.cross(z, [1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.cross(z, [0.0, 1.0, 0.0])
    y = y / np.linalg.norm(y)
    x = np.cross(y, z)
    return np.column_stack([x, y, z])


def _perpendicular_basis(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors perpendicular to unit `t` and to each other (first one ~ superior-ish)."""
    a = SUPERIOR - np.dot(SUPERIOR, t) * t
    if np.linalg.norm(a) < 1e-3:
        a = np.array([1.0, 0.0, 0.0]) - t[0] * t
    a = a / np.linalg.norm(a)
    return a, np.cross(t, a)


def _unit_disc(noise: np.ndarray) -> np.ndarray:
    """Scale rows of (N, 2) noise into the unit disc (so a 2-D offset never exceeds its amplitude)."""
    norm = np.linalg.norm(noise, axis=1, keepdims=True)
    return noise / np.maximum(norm, 1.0)


def _smooth_noise(rng: np.random.Generator, u: np.ndarray, dims: int, n_waves: int = 3, max_cycles: float = 3.0) -> np.ndarray:
    """(len(u), dims) smooth seeded noise in [-1, 1] on a parameter u in [0, 1] (sum of sinusoids)."""
    out = np.zeros((len(u), dims))
    for d in range(dims):
        freq = rng.uniform(0.5, max_cycles, n_waves)
        phase = rng.uniform(0.0, 2.0 * np.pi, n_waves)
        amp = rng.uniform(0.5, 1.0, n_waves)
        out[:, d] = np.sum(amp[None, :] * np.sin(2.0 * np.pi * freq[None, :] * u[:, None] + phase[None, :]), axis=1)
        out[:, d] /= np.sum(amp)
    return out


# ---------------------------------------------------------------------- the path
class CentrelinePath:
    """A smooth, arclength-parametrised spline of an anatomy's centreline, trimmed to where it is safe.

    The centreline polyline is resampled every ~1 mm and fitted with a cubic smoothing spline
    (`scipy.interpolate.splprep`); the smoothing is reduced until the spline keeps `margin_mm`
    of clearance wherever the polyline itself does. The usable arclength range `[s_min, s_max]` is the
    longest stretch where the spline is inside the lumen with clearance >= `margin_mm`.

    Args:
        anatomy: an object with `centreline_mm` ((K, 3) mm), `clearance_mm(points)` and
            `is_inside_lumen(points)` (an `endoar.anatomy.Anatomy`).
        margin_mm: minimum clearance between camera centre and wall, mm.
        smoothing_mm: RMS deviation the smoothing spline may take from the polyline, mm.
        step_mm: spacing of the arclength table (and of the clearance checks), mm.

    Raises:
        DataError: the anatomy has no centreline, or no stretch of it keeps the margin.
    """

    def __init__(self, anatomy, margin_mm: float = 1.0, smoothing_mm: float = 0.5, step_mm: float = 0.25):
        line = getattr(anatomy, "centreline_mm", None)
        if line is None:
            raise DataError(f"anatomy: {getattr(anatomy, 'name', 'this anatomy')!r} has no centreline_mm to plan a path on")
        pts = check_shape(line, "K 3", name="anatomy.centreline_mm")
        keep = np.r_[True, np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-9]
        pts = pts[keep]
        if len(pts) < 2:
            raise DataError(f"anatomy.centreline_mm: expected at least 2 distinct points, got {len(pts)}")
        if not margin_mm >= 0:
            raise ValueError(f"margin_mm: expected >= 0, got {margin_mm}")
        self.anatomy = anatomy
        self.margin_mm = float(margin_mm)
        self.step_mm = float(step_mm)
        dense = _resample_polyline(pts, 1.0)
        # The interpolating spline (no smoothing) sets the reference safe stretch; the smoothest
        # candidate whose stretch is nearly as long wins. Candidates are compared on clearance alone
        # (fast); the inside-the-lumen test (slow on open meshes) runs once, on the chosen fit.
        self._fit(dense, 0.0)
        ref_lo, ref_hi = self._safe_range()
        saved = (self._tck, self._u_table, self._s_table, self._s_check, self._clear, self.length_mm)
        chosen = 0.0
        for smoothing in (float(smoothing_mm), float(smoothing_mm) / 4.0):
            if smoothing <= 0.0:
                continue
            self._fit(dense, smoothing)
            lo, hi = self._safe_range()
            if hi - lo >= (ref_hi - ref_lo) - 1.0:
                chosen = smoothing
                break
        if chosen == 0.0:
            (self._tck, self._u_table, self._s_table, self._s_check, self._clear, self.length_mm) = saved
        self._inside = self._inside_table()
        lo, hi = self._safe_range()
        if not hi > lo:
            raise DataError(
                f"anatomy: no stretch of the centreline keeps margin_mm={self.margin_mm} clearance to the wall "
                f"inside the lumen (max clearance along it {float(np.max(self._clear)):.3f} mm)"
            )
        self.s_min, self.s_max = float(lo), float(hi)
        self.smoothing_mm = chosen
        logger.debug("centreline path: length %.1f mm, usable [%.1f, %.1f] mm, smoothing %.3f mm",
                     self.length_mm, self.s_min, self.s_max, chosen)

    def _fit(self, dense: np.ndarray, smoothing_mm: float) -> None:
        k = min(3, len(dense) - 1)
        tck, _ = splprep(dense.T, s=len(dense) * smoothing_mm**2, k=k)
        u = np.linspace(0.0, 1.0, max(200, 8 * len(dense)))
        p = np.stack(splev(u, tck), axis=1)
        s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))]
        self._tck, self._u_table, self._s_table = tck, u, s
        self.length_mm = float(s[-1])
        n = max(2, int(np.ceil(self.length_mm / self.step_mm)) + 1)
        self._s_check = np.linspace(0.0, self.length_mm, n)
        self._clear = np.asarray(self.anatomy.clearance_mm(self.point(self._s_check)), dtype=np.float64)
        self._inside = np.ones(n, dtype=bool)  # until _inside_table runs

    def _inside_table(self) -> np.ndarray:
        """Inside-the-lumen flags of the check points, testing only every ~2 margins of arclength.

        A point within distance d of a tested inside point whose clearance exceeds d is inside too
        (the free ball around the tested point holds it), so the skipped points inherit the flag.
        """
        n = len(self._s_check)
        k = max(1, int(np.floor(2.0 * self.margin_mm / self.step_mm)))  # untested points <= margin from a tested one
        tested = np.unique(np.r_[np.arange(0, n, k), n - 1])
        flags = np.asarray(self.anatomy.is_inside_lumen(self.point(self._s_check[tested])), dtype=bool)
        nearest = tested[np.clip(np.searchsorted(tested, np.arange(n)), 0, len(tested) - 1)]
        prev = tested[np.clip(np.searchsorted(tested, np.arange(n)) - 1, 0, len(tested) - 1)]
        out = np.zeros(n, dtype=bool)
        lookup = dict(zip(tested.tolist(), flags.tolist()))
        for cand in (nearest, prev):
            dist = np.abs(self._s_check - self._s_check[cand])  # arclength >= chord
            ok = np.array([lookup[c] for c in cand]) & (self._clear[cand] > dist)
            out |= ok
        out[tested] = flags
        return out

    def _safe_range(self) -> tuple[float, float]:
        ok = self._inside & (self._clear >= self.margin_mm)
        if not np.any(ok):
            return 0.0, 0.0
        # longest run of True
        padded = np.r_[False, ok, False].astype(np.int8)
        edges = np.flatnonzero(np.diff(padded))
        starts, stops = edges[0::2], edges[1::2]
        best = int(np.argmax(stops - starts))
        i0, i1 = starts[best], stops[best] - 1
        return float(self._s_check[i0]), float(self._s_check[i1])

    # ------------------------------------------------------------------ evaluation
    def _u(self, s) -> np.ndarray:
        return np.interp(np.asarray(s, dtype=np.float64), self._s_table, self._u_table)

    def point(self, s) -> np.ndarray:
        """(..., 3) points at arclength(s) `s`, mm."""
        s = np.asarray(s, dtype=np.float64)
        return np.stack(splev(self._u(s).ravel(), self._tck), axis=-1).reshape(s.shape + (3,))

    def tangent(self, s) -> np.ndarray:
        """(..., 3) unit tangents (towards the nasopharynx) at arclength(s) `s`."""
        s = np.asarray(s, dtype=np.float64)
        d = np.stack(splev(self._u(s).ravel(), self._tck, der=1), axis=-1)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return d.reshape(s.shape + (3,))

    def clearance(self, s) -> np.ndarray:
        """(...,) clearance of the path points to the wall (interpolated from the check table), mm."""
        return np.interp(np.asarray(s, dtype=np.float64), self._s_check, self._clear)

    def view_direction(self, s, look_ahead_mm: float = 3.0) -> np.ndarray:
        """(..., 3) unit direction from the path point at `s` to the one `look_ahead_mm` further on.

        Smoother than the tangent on a winding path; falls back to the tangent near the far end.
        """
        s = np.asarray(s, dtype=np.float64)
        ahead = np.minimum(s + look_ahead_mm, self.length_mm)
        d = self.point(ahead) - self.point(s)
        n = np.linalg.norm(d, axis=-1, keepdims=True)
        tang = self.tangent(s)
        short = n[..., 0] < 0.25 * max(look_ahead_mm, 1e-9)
        d = np.where(short[..., None], tang, d / np.maximum(n, 1e-12))
        return d

    def fraction_to_s(self, fraction) -> np.ndarray:
        """Arclength of a fraction in [0, 1] of the usable range."""
        f = np.clip(np.asarray(fraction, dtype=np.float64), 0.0, 1.0)
        return self.s_min + f * (self.s_max - self.s_min)


def _resample_polyline(pts: np.ndarray, step_mm: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.r_[0.0, np.cumsum(seg)]
    n = max(4, int(np.ceil(s[-1] / step_mm)) + 1)
    q = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(q, s, pts[:, k]) for k in range(3)], axis=1)


def _poses_along(path: CentrelinePath, s: np.ndarray, look_ahead_mm: float, offsets=None, view_dirs=None,
                 roll_rad=None, up=SUPERIOR) -> np.ndarray:
    pos = path.point(s)
    if offsets is not None:
        pos = pos + offsets
    dirs = path.view_direction(s, look_ahead_mm) if view_dirs is None else view_dirs
    poses = np.empty((len(s), 4, 4))
    prev_down = None
    for i in range(len(s)):
        rot = camera_rotation_looking_along(dirs[i], up=up, previous_down=prev_down)
        prev_down = rot[:, 1]
        if roll_rad is not None and roll_rad[i] != 0.0:
            rot = rot @ Rotation.from_rotvec([0.0, 0.0, roll_rad[i]]).as_matrix()
        poses[i] = make_transform(rot, pos[i])
    return poses


def _check_rate(rate_hz: float) -> float:
    rate = float(rate_hz)
    if not (np.isfinite(rate) and rate > 0):
        raise ValueError(f"rate_hz: expected > 0, got {rate_hz}")
    return rate


def _check_fractions(start_fraction: float, end_fraction: float) -> None:
    if not 0.0 <= start_fraction < end_fraction <= 1.0:
        raise ValueError(
            f"start_fraction, end_fraction: expected 0 <= start < end <= 1, got {start_fraction}, {end_fraction}"
        )


def _safe_offsets(path: CentrelinePath, s: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Bound lateral offsets so that each camera centre stays inside the lumen with the path's margin.

    An offset shorter than the path point's clearance keeps the camera in the free ball around that
    (inside) point, so no inside test is needed; offsets are first capped at clearance - margin
    (minus half a table step, as the table interpolates a 1-Lipschitz distance), then halved per pose
    until the measured clearance reaches the margin.
    """
    anatomy = path.anatomy
    room = np.maximum(path.clearance(s) - path.margin_mm - 0.5 * path.step_mm, 0.0)
    norm = np.linalg.norm(offsets, axis=1)
    scale = np.where(norm > room, room / np.maximum(norm, 1e-300), 1.0)
    out = offsets * scale[:, None]
    base = path.point(s)
    ok = np.zeros(len(s), dtype=bool)
    for _ in range(12):
        todo = ~ok
        if not np.any(todo):
            return out
        clear = np.asarray(anatomy.clearance_mm(base[todo] + out[todo]))
        good = clear >= path.margin_mm
        idx = np.flatnonzero(todo)
        ok[idx[good]] = True
        out[idx[~good]] *= 0.5
    out[~ok] = 0.0
    return out


# ---------------------------------------------------------------------- generators
def centreline_flythrough(
    anatomy,
    n_frames: int | None = None,
    *,
    speed_mm_s: float = 5.0,
    rate_hz: float = 30.0,
    start_fraction: float = 0.0,
    end_fraction: float = 1.0,
    margin_mm: float = 1.0,
    look_ahead_mm: float = 3.0,
    wobble_mm: float = 0.0,
    wobble_deg: float = 0.0,
    roll_deg: float = 0.0,
    seed: int = 0,
    path: CentrelinePath | None = None,
) -> Trajectory:
    """Fly along the centreline at constant speed, looking ahead along the path.

    Args:
        anatomy: an `Anatomy` with a centreline (model frame, mm).
        n_frames: number of poses, spread evenly over the chosen stretch (the speed then follows from
            `rate_hz`); None: as many as `speed_mm_s` at `rate_hz` gives.
        speed_mm_s: camera speed along the path when `n_frames` is None, mm/s.
        rate_hz: sampling rate, Hz (poses at t = i / rate_hz).
        start_fraction, end_fraction: stretch of the usable path to fly, fractions in [0, 1].
        margin_mm: minimum clearance of the camera centre to the wall, mm.
        look_ahead_mm: the optical axis points at the path point this far ahead.
        wobble_mm: amplitude of a smooth seeded lateral offset from the path (shrunk where the lumen is
            narrower than offset + margin), mm.
        wobble_deg: amplitude of a smooth seeded deviation of the view direction, degrees.
        roll_deg: amplitude of a smooth seeded roll about the optical axis, degrees.
        seed: seed of the wobble and roll.
        path: a prebuilt `CentrelinePath` of `anatomy` (reused by callers that make several trajectories).

    Returns:
        A `Trajectory` with meta {"generator": "centreline_flythrough", ...}.

    Raises:
        ValueError: bad counts, rates or fractions. DataError: no usable centreline.
    """
    rate = _check_rate(rate_hz)
    _check_fractions(start_fraction, end_fraction)
    path = path or CentrelinePath(anatomy, margin_mm=margin_mm)
    s0, s1 = (float(v) for v in path.fraction_to_s([start_fraction, end_fraction]))
    if n_frames is None:
        if not speed_mm_s > 0:
            raise ValueError(f"speed_mm_s: expected > 0, got {speed_mm_s}")
        n = int(np.floor((s1 - s0) / speed_mm_s * rate)) + 1
        s = s0 + speed_mm_s * np.arange(n) / rate
    else:
        n = int(n_frames)
        if n < 1:
            raise ValueError(f"n_frames: expected >= 1, got {n_frames}")
        s = np.linspace(s0, s1, n) if n > 1 else np.array([s0])
    rng = np.random.default_rng(seed)
    u = (s - s0) / max(s1 - s0, 1e-9)
    offsets = view_dirs = roll = None
    if wobble_mm > 0:
        noise = _unit_disc(_smooth_noise(rng, u, 2))
        tang = path.tangent(s)
        basis = [_perpendicular_basis(t) for t in tang]
        room = np.maximum(path.clearance(s) - path.margin_mm, 0.0)
        amp = np.minimum(float(wobble_mm), 0.7 * room)
        offsets = np.stack([amp[i] * (noise[i, 0] * a + noise[i, 1] * b) for i, (a, b) in enumerate(basis)])
        offsets = _safe_offsets(path, s, offsets)
    if wobble_deg > 0:
        noise = _unit_disc(_smooth_noise(rng, u, 2))
        base = path.view_direction(s, look_ahead_mm)
        view_dirs = np.empty_like(base)
        for i, d in enumerate(base):
            a, b = _perpendicular_basis(d)
            rotvec = np.radians(wobble_deg) * (noise[i, 0] * a + noise[i, 1] * b)
            view_dirs[i] = Rotation.from_rotvec(rotvec).apply(d)
    if roll_deg > 0:
        roll = np.radians(roll_deg) * _smooth_noise(rng, u, 1)[:, 0]
    poses = _poses_along(path, s, look_ahead_mm, offsets=offsets, view_dirs=view_dirs, roll_rad=roll)
    times = np.arange(n) / rate
    meta = {
        "generator": "centreline_flythrough",
        "n_frames": n,
        "rate_hz": rate,
        "speed_mm_s": float((s1 - s0) / ((n - 1) / rate)) if (n_frames is not None and n > 1) else float(speed_mm_s),
        "s_range_mm": [s0, s1],
        "margin_mm": path.margin_mm,
        "look_ahead_mm": float(look_ahead_mm),
        "wobble_mm": float(wobble_mm),
        "wobble_deg": float(wobble_deg),
        "roll_deg": float(roll_deg),
        "seed": int(seed),
    }
    return Trajectory(times, poses, meta=meta)


def forward_backward(
    anatomy,
    speed_mm_s: float = 3.0,
    rate_hz: float = 50.0,
    amplitude_mm: float = 10.0,
    cycles: int = 3,
    start_fraction: float = 0.3,
    *,
    margin_mm: float = 1.0,
    look_ahead_mm: float = 3.0,
    target_mm=None,
    tremor_mm: float = 0.0,
    seed: int = 0,
    path: CentrelinePath | None = None,
) -> Trajectory:
    """Move forward `amplitude_mm` along the centreline and back, `cycles` times, at constant speed.

    The thesis's depth-stability test (section 4.3.2): the scope is pushed in and pulled back at about
    3 mm/s while sampled at 50 Hz. The turning points fall exactly on samples, so the amplitude is
    rounded to a whole number of steps (`speed_mm_s / rate_hz` mm each); the last pose equals the first.
    The optical axis looks ahead along the path (pushing or pulling), or at `target_mm` if given.

    Args:
        anatomy: an `Anatomy` with a centreline.
        speed_mm_s: speed along the path, mm/s.
        rate_hz: sampling rate, Hz.
        amplitude_mm: forward travel of each cycle, mm.
        cycles: number of forward-backward cycles (>= 1).
        start_fraction: where the motion starts, fraction of the usable path (moved back if the
            amplitude would run past its end).
        margin_mm: minimum clearance of the camera centre to the wall, mm.
        look_ahead_mm: the optical axis points at the path point this far ahead of the camera.
        target_mm: (3,) a fixed point to keep on the optical axis instead (the thesis's virtual
            sphere on the wall), model frame, mm.
        tremor_mm: amplitude of a smooth seeded hand tremor perpendicular to the path, mm (0: none).
        seed: seed of the tremor.
        path: a prebuilt `CentrelinePath` of `anatomy`.

    Raises:
        ValueError: bad speeds, rates or counts, or an amplitude longer than the usable path.
    """
    rate = _check_rate(rate_hz)
    if not speed_mm_s > 0:
        raise ValueError(f"speed_mm_s: expected > 0, got {speed_mm_s}")
    if int(cycles) < 1:
        raise ValueError(f"cycles: expected >= 1, got {cycles}")
    if not amplitude_mm > 0:
        raise ValueError(f"amplitude_mm: expected > 0, got {amplitude_mm}")
    path = path or CentrelinePath(anatomy, margin_mm=margin_mm)
    step = speed_mm_s / rate
    n_half = max(1, int(round(amplitude_mm / step)))
    amp = n_half * step
    usable = path.s_max - path.s_min
    if amp > usable:
        raise ValueError(f"amplitude_mm: {amplitude_mm} mm exceeds the usable path length {usable:.2f} mm")
    s0 = min(float(path.fraction_to_s(start_fraction)), path.s_max - amp)
    k = np.arange(2 * n_half * int(cycles) + 1)
    phase = k % (2 * n_half)
    tri = np.where(phase <= n_half, phase, 2 * n_half - phase)  # 0..n_half..0 in whole steps
    s = s0 + tri * step
    offsets = None
    if tremor_mm > 0:
        rng = np.random.default_rng(seed)
        u = k / max(k[-1], 1)
        noise = _unit_disc(_smooth_noise(rng, u, 2, n_waves=4, max_cycles=4.0 * cycles))
        noise[-1] = noise[0] = 0.0
        basis = [_perpendicular_basis(t) for t in path.tangent(s)]
        offsets = float(tremor_mm) * np.stack([noise[i, 0] * a + noise[i, 1] * b for i, (a, b) in enumerate(basis)])
        offsets = _safe_offsets(path, s, offsets)
    view_dirs = None
    if target_mm is not None:
        target = check_shape(target_mm, "3", name="target_mm")
        pos = path.point(s) + (0.0 if offsets is None else offsets)
        view_dirs = target[None, :] - pos
        if np.any(np.linalg.norm(view_dirs, axis=1) < 1e-6):
            raise ValueError("target_mm: lies on the camera path; pick a point on the wall ahead")
    poses = _poses_along(path, s, look_ahead_mm, offsets=offsets, view_dirs=view_dirs)
    meta = {
        "generator": "forward_backward",
        "speed_mm_s": float(speed_mm_s),
        "rate_hz": rate,
        "amplitude_mm": float(amp),
        "amplitude_requested_mm": float(amplitude_mm),
        "cycles": int(cycles),
        "s_start_mm": s0,
        "margin_mm": path.margin_mm,
        "target_mm": None if target_mm is None else np.asarray(target_mm, dtype=float).tolist(),
        "tremor_mm": float(tremor_mm),
        "seed": int(seed),
    }
    return Trajectory(k / rate, poses, meta=meta)


def forward_backward_sway(
    anatomy,
    duration_s: float = 30.0,
    speed_mm_s: float = 3.0,
    rate_hz: float = 50.0,
    amplitude_mm: float = 3.0,
    start_fraction: float = 0.3,
    *,
    sway_mm: float = 1.5,
    sway_period_s=(5.3, 7.9),
    target_mm=None,
    gaze_deg: float = 0.0,
    gaze_period_s=(9.7, 13.1),
    seed: int = 0,
    margin_mm: float = 1.0,
    look_ahead_mm: float = 3.0,
    path: CentrelinePath | None = None,
) -> Trajectory:
    """Push-pull along the centreline for `duration_s` with a lateral sway across it.

    Along the path: a triangle wave of `amplitude_mm` at `speed_mm_s` (as `forward_backward`, but for a
    given duration: it need not end where it started). Across it: a Lissajous sway
    `sway_mm * (sin(2 pi t / T1 + p1) a + sin(2 pi t / T2 + p2) b)` in the plane perpendicular to the
    path (a, b as the tremor of `forward_backward`; phases seeded), bounded per pose so that the camera
    keeps `margin_mm` of clearance (the sway is smaller where the airway is narrow). The optical axis
    looks at `target_mm` (or ahead along the path), turned away from it by a smooth gaze wander of
    up to `gaze_deg` (two sinusoids of periods `gaze_period_s` about the image axes; 0: exactly on it).

    Args:
        anatomy: an `Anatomy` with a centreline.
        duration_s: length, s (> 0); samples at k / rate_hz, k = 0 .. round(duration_s * rate_hz).
        speed_mm_s: speed along the path, mm/s.
        rate_hz: sampling rate, Hz.
        amplitude_mm: forward travel of each push, mm.
        start_fraction: where the motion starts, fraction of the usable path (moved back if the
            amplitude would run past its end).
        sway_mm: amplitude of the lateral sway per axis, mm (0: none).
        sway_period_s: (T1, T2) periods of the sway's two axes, s.
        target_mm: (3,) a fixed point the optical axis looks at (a virtual sphere on the wall), model
            frame, mm; None: look ahead along the path.
        gaze_deg: largest turn of the optical axis away from the target per image axis, deg.
        gaze_period_s: periods of the gaze wander about the two image axes, s.
        seed: seed of the sway and gaze phases.
        margin_mm, look_ahead_mm, path: as `forward_backward`.

    Raises:
        ValueError: bad durations, speeds, rates, amplitudes or periods, an amplitude longer than the
            usable path, or a target on the camera path.
    """
    rate = _check_rate(rate_hz)
    if not (np.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"duration_s: expected > 0 s, got {duration_s}")
    if not speed_mm_s > 0:
        raise ValueError(f"speed_mm_s: expected > 0, got {speed_mm_s}")
    if not amplitude_mm > 0:
        raise ValueError(f"amplitude_mm: expected > 0, got {amplitude_mm}")
    if not (sway_mm >= 0 and gaze_deg >= 0):
        raise ValueError(f"sway_mm, gaze_deg: expected >= 0, got {sway_mm}, {gaze_deg}")
    periods = np.asarray(sway_period_s, dtype=np.float64).ravel()
    g_periods = np.asarray(gaze_period_s, dtype=np.float64).ravel()
    if periods.shape != (2,) or g_periods.shape != (2,) or not (np.all(periods > 0) and np.all(g_periods > 0)):
        raise ValueError(f"sway_period_s, gaze_period_s: expected two periods > 0 s each, got {sway_period_s}, "
                         f"{gaze_period_s}")
    path = path or CentrelinePath(anatomy, margin_mm=margin_mm)
    amp = float(amplitude_mm)
    usable = path.s_max - path.s_min
    if amp > usable:
        raise ValueError(f"amplitude_mm: {amplitude_mm} mm exceeds the usable path length {usable:.2f} mm")
    s0 = min(float(path.fraction_to_s(start_fraction)), path.s_max - amp)
    n = int(round(float(duration_s) * rate)) + 1
    t = np.arange(n) / rate
    travel = (speed_mm_s * t) % (2.0 * amp)
    s = s0 + np.where(travel <= amp, travel, 2.0 * amp - travel)
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0.0, 2.0 * np.pi, 4)
    offsets = None
    if sway_mm > 0:
        wave = np.stack([np.sin(2.0 * np.pi * t / periods[i] + phase[i]) for i in range(2)], axis=1)
        basis = [_perpendicular_basis(tg) for tg in path.tangent(s)]
        offsets = float(sway_mm) * np.stack([wave[i, 0] * a + wave[i, 1] * b for i, (a, b) in enumerate(basis)])
        offsets = _safe_offsets(path, s, offsets)
    pos = path.point(s) + (0.0 if offsets is None else offsets)
    if target_mm is not None:
        target = check_shape(target_mm, "3", name="target_mm")
        dirs = target[None, :] - pos
        if np.any(np.linalg.norm(dirs, axis=1) < 1e-6):
            raise ValueError("target_mm: lies on the camera path; pick a point on the wall ahead")
    else:
        dirs = path.view_direction(s, look_ahead_mm)
    dirs = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    if gaze_deg > 0:
        ang = np.radians(float(gaze_deg)) * np.stack(
            [np.sin(2.0 * np.pi * t / g_periods[i] + phase[2 + i]) for i in range(2)], axis=1)
        for i in range(n):
            a, b = _perpendicular_basis(dirs[i])
            dirs[i] = Rotation.from_rotvec(ang[i, 0] * a + ang[i, 1] * b).apply(dirs[i])
    poses = _poses_along(path, s, look_ahead_mm, offsets=offsets, view_dirs=dirs)
    lateral = np.zeros(n) if offsets is None else np.linalg.norm(offsets, axis=1)
    meta = {
        "generator": "forward_backward_sway",
        "duration_s": float(t[-1]),
        "speed_mm_s": float(speed_mm_s),
        "rate_hz": rate,
        "amplitude_mm": amp,
        "s_start_mm": s0,
        "sway_mm": float(sway_mm),
        "sway_period_s": periods.tolist(),
        "sway_max_mm": float(lateral.max()),
        "sway_rms_mm": float(np.sqrt(np.mean(lateral**2))),
        "gaze_deg": float(gaze_deg),
        "gaze_period_s": g_periods.tolist(),
        "margin_mm": path.margin_mm,
        "target_mm": None if target_mm is None else np.asarray(target_mm, dtype=float).tolist(),
        "seed": int(seed),
    }
    return Trajectory(t, poses, meta=meta)


def look_around(
    anatomy,
    n_frames: int,
    seed: int = 0,
    *,
    cone_deg: float = 35.0,
    roll_deg: float = 25.0,
    max_offset_mm: float = 3.0,
    margin_mm: float = 1.0,
    rate_hz: float = 30.0,
    start_fraction: float = 0.0,
    end_fraction: float = 1.0,
    look_ahead_mm: float = 3.0,
    path: CentrelinePath | None = None,
) -> Trajectory:
    """Random views along the centreline: position, view direction within a cone, roll.

    Each pose: an arclength uniform on the chosen stretch, a lateral offset in a random direction
    perpendicular to the path (uniform in [0, min(max_offset_mm, clearance - margin)], and rejected
    until the camera keeps `margin_mm` to the wall), a view direction uniform on the spherical cap of
    half-angle `cone_deg` about the path's look-ahead direction, and a roll uniform in +-`roll_deg`.

    Args:
        anatomy: an `Anatomy` with a centreline.
        n_frames: number of poses (>= 1).
        seed: seed of every random choice.
        cone_deg: half-angle of the view cone, degrees.
        roll_deg: maximum roll about the optical axis, degrees.
        max_offset_mm: maximum lateral offset from the path, mm.
        margin_mm: minimum clearance of the camera centre to the wall, mm.
        rate_hz: time stamps t = i / rate_hz (the poses jump; `at` between them is only a blend).
        start_fraction, end_fraction: stretch of the usable path to sample.
        look_ahead_mm: the cone's axis points at the path point this far ahead.
        path: a prebuilt `CentrelinePath` of `anatomy`.
    """
    rate = _check_rate(rate_hz)
    _check_fractions(start_fraction, end_fraction)
    n = int(n_frames)
    if n < 1:
        raise ValueError(f"n_frames: expected >= 1, got {n_frames}")
    if not 0.0 <= cone_deg < 180.0:
        raise ValueError(f"cone_deg: expected in [0, 180), got {cone_deg}")
    path = path or CentrelinePath(anatomy, margin_mm=margin_mm)
    rng = np.random.default_rng(seed)
    s0, s1 = (float(v) for v in path.fraction_to_s([start_fraction, end_fraction]))
    s = rng.uniform(s0, s1, n)
    tang = path.tangent(s)
    room = np.clip(path.clearance(s) - path.margin_mm, 0.0, float(max_offset_mm))
    phi = rng.uniform(0.0, 2.0 * np.pi, n)
    mag = room * rng.uniform(0.0, 1.0, n)
    offsets = np.empty((n, 3))
    for i in range(n):
        a, b = _perpendicular_basis(tang[i])
        offsets[i] = mag[i] * (np.cos(phi[i]) * a + np.sin(phi[i]) * b)
    offsets = _safe_offsets(path, s, offsets)
    base = path.view_direction(s, look_ahead_mm)
    cos_t = rng.uniform(np.cos(np.radians(cone_deg)), 1.0, n)
    sin_t = np.sqrt(np.maximum(0.0, 1.0 - cos_t**2))
    psi = rng.uniform(0.0, 2.0 * np.pi, n)
    dirs = np.empty((n, 3))
    for i in range(n):
        a, b = _perpendicular_basis(base[i])
        dirs[i] = cos_t[i] * base[i] + sin_t[i] * (np.cos(psi[i]) * a + np.sin(psi[i]) * b)
    roll = np.radians(roll_deg) * rng.uniform(-1.0, 1.0, n)
    poses = _poses_along(path, s, look_ahead_mm, offsets=offsets, view_dirs=dirs, roll_rad=roll)
    meta = {
        "generator": "look_around",
        "n_frames": n,
        "seed": int(seed),
        "cone_deg": float(cone_deg),
        "roll_deg": float(roll_deg),
        "max_offset_mm": float(max_offset_mm),
        "margin_mm": path.margin_mm,
        "rate_hz": rate,
        "s_range_mm": [s0, s1],
    }
    return Trajectory(np.arange(n) / rate, poses, meta=meta)
