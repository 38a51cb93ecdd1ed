"""The electromagnetic tracker's physics (thesis eqs. 2.8-2.9): transmitter dipoles, the field generator, the
sensor coils and their noise, the measurement volume, and pose-error helpers. Frames, units and the model are
in `endoar.devices.em` (the package docstring)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from endoar.checks import check_shape
from endoar.errors import ShapeError
from endoar.geometry.so3 import exp_so3_one, skew


def _einsum_vecdot(a, b):
    return np.einsum("...j,...j->...", a, b)


vecdot = getattr(np, "vecdot", _einsum_vecdot)  # numpy >= 2 has the (fast) gufunc

#: Folded constants of eqs. 2.8-2.9 (mu0/4pi * N A I * w N A): a coil 300 mm out sees up to ~30 "uV".
DEFAULT_GAIN = 1.0e9


# ---------------------------------------------------------------------- small helpers
def dipole_field(r, moment) -> np.ndarray:
    """Field of point dipoles (eq. 2.8, constants folded), broadcasting over leading dimensions.

    Args:
        r: (..., 3) vectors from the dipole to the observation points, mm.
        moment: (..., 3) dipole moments (unit moments give B in 1/mm^3).

    Returns:
        (..., 3) field `3 (m . r) r / |r|^5 - m / |r|^3`.
    """
    inv_r2 = 1.0 / np.sum(r * r, axis=-1)
    inv_r3 = inv_r2 * np.sqrt(inv_r2)
    mr = np.sum(moment * r, axis=-1)
    return ((3.0 * mr * inv_r2 * inv_r3)[..., None]) * r - inv_r3[..., None] * moment


def shortest_arc_rotation(axis) -> np.ndarray:
    """Rotation taking the tracker's +z to `axis` by the shortest arc (the 5-DoF roll convention).

    Args:
        axis: (..., 3) directions (normalised here).

    Returns:
        (..., 3, 3) rotations R with R[..., :, 2] = axis / |axis| and no twist about z (the unit
        quaternion (w, x, y, z) ~ (1 + n_z, -n_y, n_x, 0)); for an axis of exactly -z, 180 deg about
        the tracker's x. Orthonormal to rounding everywhere, including next to -z.
    """
    n = np.asarray(axis, dtype=np.float64)
    n = n / np.linalg.norm(n, axis=-1, keepdims=True)
    x, y, z = n[..., 0], n[..., 1], n[..., 2]
    rho2 = x * x + y * y
    # 1 + z without cancellation near z = -1 (1 - z^2 = x^2 + y^2 for a unit axis)
    w = np.where(z >= 0, 1.0 + z, rho2 / np.maximum(1.0 - z, 1e-300))
    flip = (w <= 0.0) | (w * w + rho2 == 0.0)
    w = np.where(flip, 0.0, w)
    qx = np.where(flip, 1.0, -y)
    qy = np.where(flip, 0.0, x)
    norm = np.sqrt(w * w + qx * qx + qy * qy)
    w, qx, qy = w / norm, qx / norm, qy / norm
    out = np.empty(n.shape[:-1] + (3, 3))
    out[..., 0, 0] = 1.0 - 2.0 * qy * qy
    out[..., 0, 1] = 2.0 * qx * qy
    out[..., 0, 2] = 2.0 * w * qy
    out[..., 1, 0] = 2.0 * qx * qy
    out[..., 1, 1] = 1.0 - 2.0 * qx * qx
    out[..., 1, 2] = -2.0 * w * qx
    out[..., 2, 0] = -2.0 * w * qy
    out[..., 2, 1] = 2.0 * w * qx
    out[..., 2, 2] = 1.0 - 2.0 * (qx * qx + qy * qy)
    return out


def pose_errors(estimate, truth, dof: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """Position (mm) and orientation (deg) errors of sensor poses.

    Args:
        estimate: (..., 4, 4) estimated `tracker_from_sensor`.
        truth: (..., 4, 4) true `tracker_from_sensor`.
        dof: 6 -> full rotation angle of `inv(truth) @ estimate`; 5 -> angle between the z axes
            (the coil axis; roll is not observable).

    Returns:
        (position_mm, orientation_deg), each shaped like the batch; NaN where the estimate is NaN.
    """
    e = np.asarray(estimate, dtype=np.float64)
    g = np.asarray(truth, dtype=np.float64)
    pos = np.linalg.norm(e[..., :3, 3] - g[..., :3, 3], axis=-1)
    if dof == 5:
        cosang = np.sum(e[..., :3, 2] * g[..., :3, 2], axis=-1)
        sinang = np.linalg.norm(np.cross(e[..., :3, 2], g[..., :3, 2]), axis=-1)
        ang = np.arctan2(sinang, cosang)
    else:
        delta = np.swapaxes(g[..., :3, :3], -1, -2) @ e[..., :3, :3]
        tr = np.trace(delta, axis1=-2, axis2=-1)
        skew = np.stack(
            [delta[..., 2, 1] - delta[..., 1, 2], delta[..., 0, 2] - delta[..., 2, 0], delta[..., 1, 0] - delta[..., 0, 1]],
            axis=-1,
        )
        ang = np.arctan2(0.5 * np.linalg.norm(skew, axis=-1), 0.5 * (tr - 1.0))  # well conditioned near 0
    return pos, np.degrees(ang)


# ---------------------------------------------------------------------- volume, generator, sensor
@dataclass(frozen=True, eq=False)
class MeasurementVolume:
    """Axis-aligned box in the tracker frame where the tracker is characterised.

    The default is Aurora-like: 500 x 500 x 500 mm, from 50 mm to 550 mm in front of the field
    generator's face (x, y in [-250, 250], z in [50, 550]).

    Attributes:
        lo_mm: (3,) lower corner, tracker frame, mm.
        hi_mm: (3,) upper corner, tracker frame, mm.
    """

    lo_mm: np.ndarray = field(default_factory=lambda: np.array([-250.0, -250.0, 50.0]))
    hi_mm: np.ndarray = field(default_factory=lambda: np.array([250.0, 250.0, 550.0]))

    def __post_init__(self):
        lo = check_shape(self.lo_mm, "3", name="lo_mm").copy()
        hi = check_shape(self.hi_mm, "3", name="hi_mm").copy()
        if np.any(hi <= lo):
            raise ShapeError(f"hi_mm must exceed lo_mm on every axis, got lo={lo.tolist()} hi={hi.tolist()}")
        if lo[2] <= 0:
            raise ShapeError(f"lo_mm[2]: the volume must lie in front of the generator (z > 0), got {lo[2]}")
        lo.setflags(write=False)
        hi.setflags(write=False)
        object.__setattr__(self, "lo_mm", lo)
        object.__setattr__(self, "hi_mm", hi)

    @property
    def centre_mm(self) -> np.ndarray:
        return 0.5 * (self.lo_mm + self.hi_mm)

    def contains(self, points_tracker) -> np.ndarray:
        """(...,) bool: points (..., 3) inside the box (boundary included)."""
        p = np.asarray(points_tracker, dtype=np.float64)
        return np.all((p >= self.lo_mm) & (p <= self.hi_mm), axis=-1)

    def to_dict(self) -> dict:
        return {"shape": "box", "lo_mm": self.lo_mm.tolist(), "hi_mm": self.hi_mm.tolist()}


def _unit_rows(x, name: str) -> np.ndarray:
    arr = check_shape(x, "K 3", name=name)
    norms = np.linalg.norm(arr, axis=1)
    if np.any(norms < 1e-12):
        raise ShapeError(f"{name}: rows must be non-zero directions, got a zero row")
    return arr / norms[:, None]


def _aurora_like_coils() -> tuple[np.ndarray, np.ndarray]:
    """Eight transmitter coils inside a 200 x 200 x 70 mm planar housing (front face at z = 0).

    Four coils sit at the corners of a 150 mm square at z = -20 mm, four at its edge midpoints at
    z = -45 mm. Coil i's moment points at azimuth 45 deg * (i + 1) about the face normal, 15 deg out
    of the face plane (a "turnstile"): of a family of such patterns (azimuth step, phase, tilt,
    alternating tilt) it minimised the Cramer-Rao bound of the position over poses across the
    volume, for 6-DoF and 5-DoF sensors alike (~0.46 and ~1.0 mm median at the default noise,
    without micro-motion), so the eight fields span all three directions everywhere.
    """
    s = 75.0
    pos = np.array(
        [
            [-s, -s, -20.0], [s, -s, -20.0], [s, s, -20.0], [-s, s, -20.0],
            [0.0, -s, -45.0], [s, 0.0, -45.0], [0.0, s, -45.0], [-s, 0.0, -45.0],
        ]
    )
    azimuth = np.radians(45.0 * (np.arange(8) + 1))
    tilt = np.radians(15.0)
    mom = np.stack([np.cos(azimuth) * np.cos(tilt), np.sin(azimuth) * np.cos(tilt), np.full(8, np.sin(tilt))], axis=1)
    return pos, mom


@dataclass(frozen=True, eq=False)
class FieldGenerator:
    """Transmitter coils at known poses: the field generator of an AC electromagnetic tracker.

    Attributes:
        coil_positions_mm: (K, 3) coil centres, tracker frame, mm (K >= 6).
        coil_moments: (K, 3) unit moment directions (normalised on construction), tracker frame.
        gain: folded constants of eqs. 2.8-2.9 (> 0); `V = gain * B . n`.
        volume: the characterised measurement volume.
        name: a label.

    The default (`FieldGenerator()`) is the Aurora-like planar generator of `_aurora_like_coils`.
    """

    coil_positions_mm: np.ndarray = None
    coil_moments: np.ndarray = None
    gain: float = DEFAULT_GAIN
    volume: MeasurementVolume = field(default_factory=MeasurementVolume)
    name: str = "aurora-like planar, 8 coils"

    def __post_init__(self):
        if self.coil_positions_mm is None and self.coil_moments is None:
            pos, mom = _aurora_like_coils()
        else:
            pos = check_shape(self.coil_positions_mm, "K 3", name="coil_positions_mm")
            mom = _unit_rows(self.coil_moments, "coil_moments")
            if len(mom) != len(pos):
                raise ShapeError(f"coil_moments: expected {len(pos)} rows to match coil_positions_mm, got {len(mom)}")
        if len(pos) < 6:
            raise ShapeError(f"coil_positions_mm: a 6-DoF solve needs at least 6 transmitter coils, got {len(pos)}")
        if not (np.isfinite(self.gain) and self.gain > 0):
            raise ShapeError(f"gain: expected a positive finite number, got {self.gain}")
        if np.any(self.volume.contains(pos)):
            raise ShapeError("coil_positions_mm: transmitter coils must lie outside the measurement volume")
        pos, mom = np.array(pos, copy=True), np.array(mom, copy=True)
        pos.setflags(write=False)
        mom.setflags(write=False)
        object.__setattr__(self, "coil_positions_mm", pos)
        object.__setattr__(self, "coil_moments", mom)
        object.__setattr__(self, "gain", float(self.gain))

    @property
    def n_coils(self) -> int:
        return len(self.coil_positions_mm)

    def field(self, points_tracker) -> np.ndarray:
        """Unit-moment field of every transmitter at points.

        Args:
            points_tracker: (..., 3) observation points, tracker frame, mm.

        Returns:
            (..., K, 3) B_i(p), 1/mm^3 (multiply by `gain` and dot with a coil axis for a voltage).
        """
        p = np.asarray(points_tracker, dtype=np.float64)
        return dipole_field(p[..., None, :] - self.coil_positions_mm, self.coil_moments)

    def voltages(self, points_tracker, axes_tracker) -> np.ndarray:
        """Induced voltages (eq. 2.9) in receive coils.

        Args:
            points_tracker: (..., 3) coil centres, tracker frame, mm.
            axes_tracker: (..., 3) unit coil axes, tracker frame.

        Returns:
            (..., K) voltages, one per transmitter.
        """
        n = np.asarray(axes_tracker, dtype=np.float64)
        return self.gain * np.einsum("...kj,...j->...k", self.field(points_tracker), n)

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "coil_positions_mm": self.coil_positions_mm.tolist(),
            "coil_moments": self.coil_moments.tolist(),
            "gain": self.gain,
            "volume": self.volume.to_dict(),
        }


@dataclass(frozen=True, eq=False)
class SensorCoils:
    """Receive coils of one sensor, in the sensor frame (see the module docstring).

    Use `SensorCoils.five_dof()` or `SensorCoils.six_dof(...)`.

    Attributes:
        offsets_mm: (S, 3) coil centres, sensor frame, mm.
        axes: (S, 3) unit coil axes, sensor frame.
    """

    offsets_mm: np.ndarray
    axes: np.ndarray

    def __post_init__(self):
        off = np.array(check_shape(self.offsets_mm, "S 3", name="offsets_mm"), copy=True)
        ax = np.array(_unit_rows(self.axes, "axes"), copy=True)
        if len(ax) != len(off) or len(off) not in (1, 2):
            raise ShapeError(f"offsets_mm/axes: expected 1 (5-DoF) or 2 (6-DoF) coils each, got {len(off)} and {len(ax)}")
        if len(off) == 1 and (np.any(np.abs(off) > 0) or not np.allclose(ax[0], [0, 0, 1])):
            raise ShapeError("a 5-DoF sensor's coil sits at the sensor origin along +z; use SensorCoils.five_dof()")
        if len(off) == 2:
            sin_angle = np.linalg.norm(np.cross(ax[0], ax[1]))
            if sin_angle < np.sin(np.radians(5.0)):
                raise ShapeError(
                    f"axes: the two coils of a 6-DoF sensor must be >= 5 deg from parallel, got "
                    f"{np.degrees(np.arcsin(min(sin_angle, 1.0))):.2f} deg"
                )
        off.setflags(write=False)
        ax.setflags(write=False)
        object.__setattr__(self, "offsets_mm", off)
        object.__setattr__(self, "axes", ax)

    @classmethod
    def five_dof(cls) -> "SensorCoils":
        """One coil at the sensor origin along +z (position + axis; roll unobservable)."""
        return cls(np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]]))

    @classmethod
    def six_dof(cls, angle_deg: float = 90.0, separation_mm: float = 1.5) -> "SensorCoils":
        """Two 5-DoF coils `separation_mm` apart along z, axes `angle_deg` apart (in the x-z plane).

        Coil 0 at z = -separation/2 along +z; coil 1 at z = +separation/2 along
        (sin a, 0, cos a). The Aurora's 6-DoF sensor is 1.8 x 9 mm (thesis Fig. 2.20a).
        """
        if not (5.0 <= angle_deg <= 175.0):
            raise ShapeError(f"angle_deg: expected within [5, 175] deg, got {angle_deg}")
        a = np.radians(angle_deg)
        h = 0.5 * float(separation_mm)
        return cls(np.array([[0.0, 0.0, -h], [0.0, 0.0, h]]), np.array([[0.0, 0.0, 1.0], [np.sin(a), 0.0, np.cos(a)]]))

    @property
    def n_coils(self) -> int:
        return len(self.offsets_mm)

    @property
    def dof(self) -> int:
        return 5 if self.n_coils == 1 else 6

    def coils_in_tracker(self, tracker_from_sensor) -> tuple[np.ndarray, np.ndarray]:
        """Coil centres (..., S, 3) and unit axes (..., S, 3) in the tracker frame for (..., 4, 4) poses."""
        t = np.asarray(tracker_from_sensor, dtype=np.float64)
        rot = t[..., :3, :3]
        p = np.einsum("...ij,sj->...si", rot, self.offsets_mm) + t[..., None, :3, 3]
        n = np.einsum("...ij,sj->...si", rot, self.axes)
        return p, n

    def to_dict(self) -> dict:
        return {"dof": self.dof, "offsets_mm": self.offsets_mm.tolist(), "axes": self.axes.tolist()}


@dataclass(frozen=True)
class EMNoise:
    """Measurement noise: receiver voltage noise plus micro-motion of the sensor.

    Voltage noise is independent Gaussian per channel with `sigma_i = sqrt(floor**2 + (relative * V_i)**2)`.
    The absolute floor (receiver electronics) makes the error grow steeply with distance from the
    generator (the signal falls as 1/r^3); the relative part (drive-current and gain jitter) sets a
    distance-independent share. On top, the sensor's true pose jitters by a small random rotation
    (RMS angle `orientation_jitter_deg`) and shift (RMS `position_jitter_mm`) per sample: vibration
    in its mount and coil-axis noise that voltage noise alone under-represents. The jittered pose is
    what the coils really see, so it does not raise the residual.

    The defaults are calibrated (bench/bench_em.py, tests/devices/test_em.py) so that a static 6-DoF
    sensor at the centre of the default volume, (0, 0, 300) mm, shows ~0.6 mm RMS position and
    ~0.35 deg RMS orientation error (Aurora-like), ~0.15 mm at 100 mm and 3-5 mm at the far face.

    Attributes:
        floor: absolute voltage sigma, voltage units (>= 0).
        relative: relative voltage sigma, fraction of |V| (>= 0).
        orientation_jitter_deg: RMS angle of the per-sample rotation jitter, deg (>= 0).
        position_jitter_mm: RMS length of the per-sample position jitter, mm (>= 0).
    """

    floor: float = 0.025
    relative: float = 0.0035
    orientation_jitter_deg: float = 0.25
    position_jitter_mm: float = 0.0

    def __post_init__(self):
        for name in ("floor", "relative", "orientation_jitter_deg", "position_jitter_mm"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
                raise ShapeError(f"{name}: expected a finite number >= 0, got {v!r}")
        if self.floor == 0 and self.relative == 0:
            raise ShapeError("EMNoise: floor and relative cannot both be 0 (the solver normalises by sigma)")

    def sigma(self, voltages) -> np.ndarray:
        """Per-channel voltage sigma (same shape as `voltages`)."""
        v = np.asarray(voltages, dtype=np.float64)
        return np.sqrt(self.floor**2 + (self.relative * v) ** 2)

    def sample(self, voltages, rng: np.random.Generator) -> np.ndarray:
        """Noisy copy of `voltages` (any shape)."""
        v = np.asarray(voltages, dtype=np.float64)
        return v + rng.standard_normal(v.shape) * self.sigma(v)

    def jitter_pose(self, tracker_from_sensor: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """The (4, 4) pose moved by one draw of the micro-motion (a copy; unchanged if both are 0)."""
        out = np.array(tracker_from_sensor, dtype=np.float64, copy=True)
        if self.orientation_jitter_deg > 0:
            w = rng.standard_normal(3) * (np.radians(self.orientation_jitter_deg) / math.sqrt(3.0))
            out[:3, :3] = exp_so3_one(w) @ out[:3, :3]
        if self.position_jitter_mm > 0:
            out[:3, 3] += rng.standard_normal(3) * (self.position_jitter_mm / math.sqrt(3.0))
        return out

    def to_dict(self) -> dict:
        return {
            "floor": self.floor,
            "relative": self.relative,
            "orientation_jitter_deg": self.orientation_jitter_deg,
            "position_jitter_mm": self.position_jitter_mm,
        }


