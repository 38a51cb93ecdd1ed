"""Electromagnetic tracking physics and pose solver (thesis section 2.2.2, eqs. 2.8-2.10); numpy only.

Frames and units
----------------
- **tracker frame** (`tracker`): origin at the centre of the field generator's front face, +z out of
  the face into the measurement volume, x and y in the face plane; mm. (NDI's planar generator puts
  its volume at negative z; ours is at positive z. Convert at an adapter boundary, not here.)
- **sensor frame** (`sensor`): the frame the tracker reports, `tracker_from_sensor`. For a 6-DoF
  sensor (two coils) its origin is midway between the coil centres, +z along coil 0's axis and coil 1's
  axis in the x-z plane (x component > 0). For a 5-DoF sensor (one coil) the origin is the coil centre
  and +z its axis; the roll about z is not observable and is reported by a fixed convention:
  the *shortest-arc* rotation taking the tracker's +z to the coil axis (its quaternion has no z
  component; an axis of exactly -z is reached by 180 deg about the tracker's x).

Model (constants folded into one `gain`)
----------------------------------------
Transmitter coil i is a magnetic dipole at `c_i` with unit moment `m_i` (eq. 2.8 without `e^{-jwt}`;
`mu0/4pi * N A I` goes into the gain)::

    B_i(p) = 3 (m_i . r) r / |r|^5 - m_i / |r|^3,    r = p - c_i          [1 / mm^3]

A receive coil with centre `p` and unit axis `n` picks up the quasi-static amplitude (eq. 2.9; the
receiver's `-jw N A` goes into the gain)::

    V_i = gain * B_i(p) . n                                           [voltage units, "uV"]

Sign convention: `V_i` is the amplitude *in phase* with transmitter i's drive (AC trackers demodulate
synchronously), so it changes sign with `n`: a coil axis is recovered with its sign, not up to +/-.

The pose minimises the noise-weighted eq. 2.10, `sum_i ((V_i^model - V_i^measured) / sigma_i)^2`, with
`sigma_i` from `EMNoise` evaluated at the measured voltages. The solver's `quality` is the normalised
residual `sqrt(cost / (n_measurements - dof))`: ~1 for a clean field, >> 1 when the measured field is
not the model's (metal nearby, or a sensor outside the range where the model and the noise hold).

Field distortion (`SteelInstrument`): a ferromagnetic shaft as a chain of induced secondary dipoles,
moment `alpha_k . B_i(q_k)` for transmitter i at shaft point q_k (first-order: no coupling between the
shaft points, no eddy currents). It is added to the *measured* voltages only, never to the model.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg.lapack import dposv

from endoar.checks import check_shape
from endoar.errors import ShapeError
from endoar.geometry.so3 import exp_so3, exp_so3_one, skew
from endoar.geometry.transforms import check_transform, make_transform

logger = logging.getLogger(__name__)

__all__ = [
    "DEFAULT_GAIN",
    "MeasurementVolume",
    "FieldGenerator",
    "SensorCoils",
    "EMNoise",
    "SteelInstrument",
    "steel_instrument_near",
    "EMSolution",
    "EMPoseSolver",
    "dipole_field",
    "shortest_arc_rotation",
    "pose_errors",
]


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


def _left_jacobian_so3(w: np.ndarray) -> np.ndarray:
    """Left Jacobian of SO(3): exp(w + dw) ~= exp(J_l(w) dw) exp(w). (..., 3) -> (..., 3, 3)."""
    theta2 = np.sum(w * w, axis=-1)
    theta = np.sqrt(theta2)
    small = theta < 1e-6
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    b = np.where(small, 1.0 / 6.0 - theta2 / 120.0, (safe - np.sin(safe)) / (safe**3))
    k = skew(w)
    return np.eye(3) + a[..., None, None] * k + b[..., None, None] * (k @ k)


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


# ---------------------------------------------------------------------- distortion
@dataclass(frozen=True, eq=False)
class SteelInstrument:
    """A steel instrument shaft that distorts the field: a chain of induced secondary dipoles.

    At each of `n_dipoles` points q_k evenly along the shaft the primary field of transmitter i
    induces the moment `alpha_k . B_i(q_k)`, with the polarisability tensor
    `alpha_k = a (u u^T + transverse_ratio (I - u u^T))` (u the shaft axis; an elongated body
    magnetises most easily along its length). The secondary field adds to the sensor's voltages.

    The default strength (`polarizability_mm3` per point) is calibrated so that a shaft whose axis
    passes 20 mm from a sensor in mid-volume shifts the solved position by several mm (Schicho et al.
    report up to 5 mm for the Aurora, thesis section 2.2.2), and by < 0.05 mm at 300 mm.

    Attributes:
        tracker_from_instrument: (4, 4) instrument pose, mm; the shaft runs from the origin (tip)
            along the instrument's +z for `length_mm`.
        length_mm: shaft length, mm.
        n_dipoles: number of induced dipoles along the shaft (>= 1).
        polarizability_mm3: axial polarisability per dipole, mm^3 (>= 0).
        transverse_ratio: transverse / axial polarisability, in [0, 1].
    """

    tracker_from_instrument: np.ndarray
    length_mm: float = 120.0
    n_dipoles: int = 7
    polarizability_mm3: float = 300.0
    transverse_ratio: float = 0.3

    def __post_init__(self):
        pose = np.array(check_transform(self.tracker_from_instrument, name="tracker_from_instrument"), copy=True)
        if pose.shape != (4, 4):
            raise ShapeError(f"tracker_from_instrument: expected shape (4, 4), got {pose.shape}")
        if not (self.length_mm > 0 and int(self.n_dipoles) >= 1):
            raise ShapeError(f"length_mm > 0 and n_dipoles >= 1 expected, got {self.length_mm}, {self.n_dipoles}")
        if not (self.polarizability_mm3 >= 0 and 0 <= self.transverse_ratio <= 1):
            raise ShapeError(
                f"polarizability_mm3 >= 0 and transverse_ratio in [0, 1] expected, got "
                f"{self.polarizability_mm3}, {self.transverse_ratio}"
            )
        pose.setflags(write=False)
        object.__setattr__(self, "tracker_from_instrument", pose)
        u = pose[:3, 2]
        s = (np.arange(int(self.n_dipoles)) + 0.5) / int(self.n_dipoles) * self.length_mm
        pts = pose[:3, 3] + s[:, None] * u
        uu = np.outer(u, u)
        alpha = self.polarizability_mm3 * (uu + self.transverse_ratio * (np.eye(3) - uu))
        pts.setflags(write=False)
        alpha.setflags(write=False)
        object.__setattr__(self, "_points", pts)
        object.__setattr__(self, "_alpha", alpha)

    @property
    def dipole_points_mm(self) -> np.ndarray:
        """(P, 3) the induced dipoles' positions, tracker frame, mm."""
        return self._points

    def distance_to(self, points_tracker) -> np.ndarray:
        """(...,) closest distance (mm) from points (..., 3) to the shaft segment."""
        p = np.asarray(points_tracker, dtype=np.float64)
        a = self.tracker_from_instrument[:3, 3]
        u = self.tracker_from_instrument[:3, 2]
        s = np.clip(np.einsum("...j,j->...", p - a, u), 0.0, self.length_mm)
        return np.linalg.norm(p - (a + s[..., None] * u), axis=-1)

    def secondary_field(self, generator: FieldGenerator, points_tracker) -> np.ndarray:
        """Secondary (distorting) unit-moment field of every transmitter at points.

        Args:
            generator: the field generator whose primary field magnetises the shaft.
            points_tracker: (..., 3) observation points, tracker frame, mm.

        Returns:
            (..., K, 3) field to add to `generator.field(points)`.
        """
        q = self._points
        induced = np.einsum("ab,pkb->pka", self._alpha, generator.field(q))  # (P, K, 3)
        p = np.asarray(points_tracker, dtype=np.float64)
        r = p[..., None, None, :] - q[:, None, :]  # (..., P, 1, 3)
        return dipole_field(r, induced).sum(axis=-3)

    def to_dict(self) -> dict:
        return {
            "kind": "steel_instrument",
            "tracker_from_instrument": self.tracker_from_instrument.tolist(),
            "length_mm": self.length_mm,
            "n_dipoles": int(self.n_dipoles),
            "polarizability_mm3": self.polarizability_mm3,
            "transverse_ratio": self.transverse_ratio,
        }


def steel_instrument_near(point_tracker, distance_mm: float, offset_direction=(1.0, 0.0, 0.0),
                          shaft_direction=(0.0, 1.0, 0.0), **kwargs) -> SteelInstrument:
    """A steel shaft whose axis passes `distance_mm` from a point, with its middle closest to it.

    Args:
        point_tracker: (3,) the point (e.g. a sensor's position), tracker frame, mm.
        distance_mm: closest distance from the point to the shaft axis, mm (> 0).
        offset_direction: (3,) direction from the point to the shaft's closest point.
        shaft_direction: (3,) shaft axis direction (made perpendicular to `offset_direction`).
        **kwargs: further `SteelInstrument` fields (length_mm, n_dipoles, polarizability_mm3, ...).
    """
    p = check_shape(point_tracker, "3", name="point_tracker")
    if not distance_mm > 0:
        raise ShapeError(f"distance_mm: expected > 0, got {distance_mm}")
    d = check_shape(offset_direction, "3", name="offset_direction")
    d = d / np.linalg.norm(d)
    u = check_shape(shaft_direction, "3", name="shaft_direction")
    u = u - (u @ d) * d
    if np.linalg.norm(u) < 1e-9:
        raise ShapeError("shaft_direction: must not be parallel to offset_direction")
    u = u / np.linalg.norm(u)
    x = np.cross(d, u)
    rot = np.stack([x, d, u], axis=1)  # columns: x, y, z (= shaft)
    length = float(kwargs.get("length_mm", SteelInstrument.length_mm))
    tip = p + distance_mm * d - 0.5 * length * u
    return SteelInstrument(make_transform(rot, tip), **kwargs)


# ---------------------------------------------------------------------- solver
@dataclass(frozen=True, eq=False)
class EMSolution:
    """One pose solve.

    Attributes:
        tracker_from_sensor: (4, 4) solved pose, mm (5-DoF: shortest-arc roll convention).
        quality: normalised residual sqrt(cost / (n_measurements - dof)); ~1 for a clean field.
        converged: the step fell below tolerance within the iteration limit.
        iterations: LM iterations (of the chosen candidate).
        cold: solved from the coarse grid (no usable warm start).
    """

    tracker_from_sensor: np.ndarray
    quality: float
    converged: bool
    iterations: int
    cold: bool

    def to_dict(self) -> dict:
        return {
            "tracker_from_sensor": self.tracker_from_sensor.tolist(),
            "quality": float(self.quality),
            "converged": bool(self.converged),
            "iterations": int(self.iterations),
            "cold": bool(self.cold),
        }


class EMPoseSolver:
    """Pose of one sensor from its measured voltages: weighted least squares of eq. 2.10.

    The hand-rolled Levenberg-Marquardt (`method="lm"`, default): state = position t and rotation R,
    update `t += dt`, `R = exp([dw]) R` (left perturbation, tracker frame; for 5-DoF dw is restricted
    to the plane perpendicular to the axis), with the analytic Jacobian of the dipole model and the
    6x6 (5x5) normal equations solved by Cholesky; Gauss-Newton steps while they lower the cost,
    Marquardt damping when not. A warm solve runs a one-pose fast path; cold starts and
    `solve_batch` run the same algorithm vectorised over a batch.
    `method="scipy"` runs `scipy.optimize.least_squares(method="lm")` on the same residuals and analytic
    Jacobian (reference implementation; slower per call).

    Warm start: `solve(v, initial=previous_pose)`. Cold start (`initial=None`): for each point of a
    coarse grid over the volume (plus a margin) the coil axes that best explain the voltages follow
    from a linear least-squares solve (eq. 2.9 is linear in n), the best `n_candidates` grid points
    seed LM, and the lowest cost wins.

    Args:
        generator: the field generator.
        sensor: the sensor's coils.
        noise: noise model used for the weights and the normalised residual.
        max_iter: LM iteration limit.
        tol_mm: convergence when the position step < tol_mm and the rotation step < tol_mm / 100 rad.
        ftol: ... or when an accepted step lowers the cost by less than this fraction (the slow,
            linear convergence of a large-residual fit, e.g. in a strongly distorted field).
        grid_step_mm: cold-start grid spacing, mm.
        grid_margin_mm: grid extends this far beyond the volume (so out-of-volume sensors are found).
        n_candidates: grid points refined in a cold start.
        method: "lm" (hand-rolled, vectorised) or "scipy".
    """

    def __init__(self, generator: FieldGenerator, sensor: SensorCoils, noise: EMNoise | None = None, *,
                 max_iter: int = 30, tol_mm: float = 1e-3, ftol: float = 1e-10, grid_step_mm: float = 50.0,
                 grid_margin_mm: float = 100.0, n_candidates: int = 4, method: str = "lm"):
        if method not in ("lm", "scipy"):
            raise ShapeError(f"method: expected 'lm' or 'scipy', got {method!r}")
        if int(max_iter) < 1 or not tol_mm > 0 or not grid_step_mm > 0 or int(n_candidates) < 1:
            raise ShapeError(
                f"max_iter >= 1, tol_mm > 0, grid_step_mm > 0, n_candidates >= 1 expected, got "
                f"{max_iter}, {tol_mm}, {grid_step_mm}, {n_candidates}"
            )
        self.generator = generator
        self.sensor = sensor
        self.noise = noise if noise is not None else EMNoise()
        self.max_iter = int(max_iter)
        self.tol_mm = float(tol_mm)
        self.ftol = float(ftol)
        self.method = method
        self.n_candidates = int(n_candidates)
        self.dof = sensor.dof
        self.n_meas = sensor.n_coils * generator.n_coils
        vol = generator.volume
        lo = vol.lo_mm - grid_margin_mm
        lo[2] = max(lo[2], 0.5 * vol.lo_mm[2])  # never behind (or at) the generator's face
        hi = vol.hi_mm + grid_margin_mm
        axes = [np.arange(lo[k], hi[k] + 1e-9, grid_step_mm) for k in range(3)]
        self._grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        self._grid_b = generator.gain * generator.field(self._grid)  # (G, K, 3)
        self._c = generator.coil_positions_mm
        self._m = generator.coil_moments
        self._gain = generator.gain
        self._o = sensor.offsets_mm
        self._a = sensor.axes
        self._row_coil = np.repeat(np.arange(sensor.n_coils), generator.n_coils)
        self._c_rows = np.tile(self._c, (sensor.n_coils, 1))
        self._m_rows = np.tile(self._m, (sensor.n_coils, 1))
        # rows 0-2 map w to skew(w)^T, rows 3-5 map n to skew(n)^T (flattened 6 x 3 per coil)
        skew_t = np.swapaxes(skew(np.eye(3)), -1, -2)  # skew(e_j)^T, (3, 3, 3)
        skew_map = np.zeros((6, 6, 3))
        skew_map[:3, :3, :] = skew_t
        skew_map[3:, 3:, :] = skew_t
        self._skew_map = skew_map.reshape(6, 18)

    # ------------------------------------------------------------------ model
    def model_voltages(self, tracker_from_sensor) -> np.ndarray:
        """Noiseless model voltages (..., S, K) of sensor poses (..., 4, 4)."""
        p, n = self.sensor.coils_in_tracker(tracker_from_sensor)
        return self.generator.voltages(p, n)

    def _model_jac(self, t: np.ndarray, rot: np.ndarray):
        """Voltages (N, S, K) and Jacobians d/dt (N, S, K, 3), d/dw (N, S, K, 3) at poses (t, R)."""
        w = np.einsum("nij,sj->nsi", rot, self._o)  # (N, S, 3) coil offsets in tracker axes
        n = np.einsum("nij,sj->nsi", rot, self._a)  # (N, S, 3) coil axes
        p = t[:, None, :] + w
        r = p[:, :, None, :] - self._c  # (N, S, K, 3)
        inv_r2 = 1.0 / np.einsum("...j,...j->...", r, r)
        inv_r = np.sqrt(inv_r2)
        inv_r3 = inv_r2 * inv_r
        inv_r5 = inv_r3 * inv_r2
        m = self._m
        mr = np.sum(r * m, axis=-1)  # (N, S, K)
        nn = n[:, :, None, :]
        rn = np.sum(r * nn, axis=-1)
        mn = np.einsum("nsj,kj->nsk", n, m)
        bfield = (3.0 * mr * inv_r5)[..., None] * r - inv_r3[..., None] * m
        volt = self._gain * (3.0 * mr * rn * inv_r5 - mn * inv_r3)
        # grad_p (B . n) = G n, G = 3/r^5 (r m^T + (m.r) I + m r^T) - 15 (m.r)/r^7 r r^T (symmetric)
        gn = (3.0 * inv_r5)[..., None] * (r * mn[..., None] + mr[..., None] * nn + m * rn[..., None]) - (
            15.0 * mr * rn * inv_r5 * inv_r2
        )[..., None] * r
        jt = self._gain * gn
        # d/dw with p = t + exp(w) R o, n = exp(w) R a:  (w x Gn) + (n x B)
        jw = self._gain * (np.cross(w[:, :, None, :], gn) + np.cross(nn, bfield))
        return volt, jt, jw

    # ------------------------------------------------------------------ LM core (batched)
    def _lm(self, t: np.ndarray, rot: np.ndarray, vm: np.ndarray, wts: np.ndarray, tol_mm: float | None = None):
        """Batched Levenberg-Marquardt from poses (t (N, 3), R (N, 3, 3)).

        Args:
            vm: (N, S, K) measured voltages; wts: (N, S, K) weights 1 / sigma.

        Returns:
            t (N, 3), R (N, 3, 3), cost (N,), converged (N,) bool, iterations (N,) int.
        """
        nb = len(t)
        five = self.dof == 5
        lam = np.full(nb, 1e-3)
        iters = np.zeros(nb, dtype=int)
        done = np.zeros(nb, dtype=bool)
        converged = np.zeros(nb, dtype=bool)
        volt, jt, jw = self._model_jac(t, rot)
        e = ((volt - vm) * wts).reshape(nb, -1)
        cost = np.einsum("ni,ni->n", e, e)
        wj = wts[..., None]
        n_par = 5 if five else 6
        eye = np.eye(n_par)
        tol_mm = self.tol_mm if tol_mm is None else tol_mm
        tol_rad = tol_mm * 1e-2
        for _ in range(self.max_iter):
            jwp = np.einsum("nskj,njb->nskb", jw, rot[:, :, :2]) if five else jw
            jac = np.concatenate([jt * wj, jwp * wj], axis=-1).reshape(nb, self.n_meas, n_par)
            a_mat = np.einsum("nip,niq->npq", jac, jac)
            g_vec = np.einsum("nip,ni->np", jac, e)
            diag = np.einsum("npp->np", a_mat) + 1e-12 * np.einsum("npp->n", a_mat)[:, None]
            step = -np.linalg.solve(a_mat + (lam[:, None] * diag)[:, :, None] * eye, g_vec[..., None])[..., 0]
            step[done] = 0.0
            dt = step[:, :3]
            dw = np.einsum("nij,nj->ni", rot[:, :, :2], step[:, 3:]) if five else step[:, 3:]
            t_new = t + dt
            rot_new = exp_so3(dw) @ rot
            volt_n, jt_n, jw_n = self._model_jac(t_new, rot_new)
            e_n = ((volt_n - vm) * wts).reshape(nb, -1)
            cost_n = np.einsum("ni,ni->n", e_n, e_n)
            accept = (cost_n <= cost) & np.isfinite(cost_n) & ~done
            cost_prev = cost
            a1, a2, a3 = accept[:, None], accept[:, None, None], accept[:, None, None, None]
            t = np.where(a1, t_new, t)
            rot = np.where(a2, rot_new, rot)
            e = np.where(a1, e_n, e)
            cost = np.where(accept, cost_n, cost)
            jt = np.where(a3, jt_n, jt)
            jw = np.where(a3, jw_n, jw)
            lam = np.where(accept, np.maximum(lam * 0.2, 1e-9), lam * 10.0)
            small = (np.linalg.norm(dt, axis=1) < tol_mm) & (np.linalg.norm(dw, axis=1) < tol_rad)
            small |= accept & (cost_prev - cost <= self.ftol * cost_prev)
            iters += ~done
            converged |= small & ~done
            done |= small | (lam > 1e10)
            if np.all(done):
                break
        return t, rot, cost, converged, iters

    # ------------------------------------------------------------------ LM core (one pose, fast path)
    def _evaluate_one(self, t: np.ndarray, rot: np.ndarray, v_flat: np.ndarray, w_flat: np.ndarray):
        """Weighted Jacobian (S*K, P), weighted residual (S*K,) and cost of one pose (fast path).

        The same model as `_model_jac`, for one pose on flat (S*K, .) arrays, in ~40 small numpy
        calls: at this size per-call overhead, not arithmetic, is what costs.
        """
        s_n, k_n = self.sensor.n_coils, self.generator.n_coils
        c_rows, m_rows, gain = self._c_rows, self._m_rows, self._gain
        wn = np.concatenate([self._o @ rot.T, self._a @ rot.T], axis=1)  # (S, 6): offsets, axes
        r = (t + wn[:, :3])[self._row_coil] - c_rows
        nn = wn[self._row_coil, 3:]
        inv_r2 = 1.0 / vecdot(r, r)
        inv_r3 = inv_r2 * np.sqrt(inv_r2)
        inv_r5 = inv_r3 * inv_r2
        mr = vecdot(r, m_rows)
        rn = vecdot(r, nn)
        mn = vecdot(m_rows, nn)
        a5 = 3.0 * mr * inv_r5
        b5 = 3.0 * rn * inv_r5
        volt = (a5 * rn - mn * inv_r3) * gain
        # B = a5 r - m / r^3;  grad_p(B . n) = G n = c1 r + a5 n + b5 m (G symmetric)
        c1 = 3.0 * mn * inv_r5 - 5.0 * a5 * rn * inv_r2
        gb = np.empty((len(r), 6))
        gb[:, :3] = c1[:, None] * r + a5[:, None] * nn + b5[:, None] * m_rows
        gb[:, 3:] = a5[:, None] * r - inv_r3[:, None] * m_rows
        # d/dw = (w x Gn) + (n x B) with (a x b) = b @ skew(a)^T, per receive coil;
        # skew_map (6, 18) maps [w, n] (S, 6) to the stacked [skew(w)^T; skew(n)^T] (S, 6, 3)
        jw = np.matmul(gb.reshape(s_n, k_n, 6), (wn @ self._skew_map).reshape(s_n, 6, 3)).reshape(-1, 3)
        if self.dof == 5:
            jw = jw @ rot[:, :2]
        scale = (gain * w_flat)[:, None]
        jac = np.concatenate([gb[:, :3] * scale, jw * scale], axis=1)
        e = (volt - v_flat) * w_flat
        return jac, e, float(e @ e)

    def _lm_one(self, t: np.ndarray, rot: np.ndarray, vm: np.ndarray, wts: np.ndarray):
        """Gauss-Newton with Levenberg-Marquardt fallback for one pose (the warm-start fast path).

        The same update as `_lm`. A step below tolerance is taken without evaluating the model again
        (it cannot change the cost measurably), so a warm solve costs ~2-3 model evaluations.

        Returns:
            t (3,), R (3, 3), cost, converged, iterations.
        """
        w_flat = wts.reshape(-1)
        v_flat = vm.reshape(-1)
        five = self.dof == 5
        tol_rad = self.tol_mm * 1e-2

        def evaluate(t, rot):
            return self._evaluate_one(t, rot, v_flat, w_flat)

        jac, e, cost = evaluate(t, rot)
        lam = 0.0
        converged = False
        it = 0
        for it in range(1, self.max_iter + 1):
            a_mat = jac.T @ jac
            g_vec = jac.T @ e
            if lam > 0:
                a_mat = a_mat + lam * np.diag(np.diag(a_mat) + 1e-12 * np.trace(a_mat))
            _, step, info = dposv(a_mat, g_vec)  # Cholesky solve of the normal equations (~3 us)
            if info != 0:
                lam = max(lam * 10.0, 1e-3)
                if lam > 1e10:
                    break
                continue
            step = -step
            dt = step[:3]
            dw = rot[:, :2] @ step[3:] if five else step[3:]
            t_new = t + dt
            rot_new = exp_so3_one(dw) @ rot
            if math.sqrt(dt @ dt) < self.tol_mm and math.sqrt(dw @ dw) < tol_rad:
                t, rot, converged = t_new, rot_new, True  # a step this small cannot change the cost
                break
            jac_n, e_n, cost_n = evaluate(t_new, rot_new)
            if cost_n <= cost:
                stalled = cost - cost_n <= self.ftol * cost  # large residual (distortion): linear convergence
                t, rot, jac, e, cost = t_new, rot_new, jac_n, e_n, cost_n
                lam = 0.0 if lam <= 1e-3 else lam * 0.1
                if stalled:
                    converged = True
                    break
            else:
                lam = max(lam * 10.0, 1e-3)
                if lam > 1e10:
                    break
        return t, rot, cost, converged, it

    def _weights(self, vm: np.ndarray) -> np.ndarray:
        return 1.0 / self.noise.sigma(vm)

    def _quality(self, cost) -> np.ndarray:
        return np.sqrt(np.asarray(cost) / max(self.n_meas - self.dof, 1))

    def _canonical(self, t: np.ndarray, rot: np.ndarray) -> np.ndarray:
        if self.dof == 5:
            rot = shortest_arc_rotation(rot[..., :, 2])
        out = np.zeros(t.shape[:-1] + (4, 4))
        out[..., :3, :3] = rot
        out[..., :3, 3] = t
        out[..., 3, 3] = 1.0
        return out

    # ------------------------------------------------------------------ cold start
    def grid_candidates(self, voltages) -> np.ndarray:
        """Cold-start seeds: the `n_candidates` best grid poses for measured voltages (S, K).

        At every grid point each coil's axis follows from the linear least squares
        `min_n sum_i w_i^2 (gain B_i(p) . n - V_i)^2`, normalised to unit length before the grid point
        is scored; the coil offsets (~1 mm) are ignored here.

        Returns:
            (n_candidates, 4, 4) seed poses `tracker_from_sensor`, best first.
        """
        vm = check_shape(voltages, "S K", name="voltages")
        w2 = self._weights(vm) ** 2  # (S, K)
        bg = self._grid_b  # (G, K, 3)
        normal = np.einsum("sk,gki,gkj->gsij", w2, bg, bg)  # (G, S, 3, 3)
        rhs = np.einsum("sk,gki,sk->gsi", w2, bg, vm)
        axes = np.linalg.solve(normal + 1e-12 * np.eye(3), rhs[..., None])[..., 0]  # (G, S, 3)
        # score with unit axes: a free-length axis would explain a near sensor from far away
        axes = axes / np.maximum(np.linalg.norm(axes, axis=-1, keepdims=True), 1e-300)
        pred = np.einsum("gki,gsi->gsk", bg, axes)
        res = np.einsum("sk,gsk->g", w2, (pred - vm) ** 2)
        best = np.argsort(res)[: self.n_candidates]
        n_est = axes[best]
        if self.dof == 5:
            rot = shortest_arc_rotation(n_est[:, 0])
        else:
            # Kabsch: R minimising sum_s |R a_s - n_s|^2
            h = np.einsum("si,csj->cij", self._a, n_est)
            u, _, vt = np.linalg.svd(h)
            d = np.sign(np.linalg.det(np.swapaxes(vt, -1, -2) @ np.swapaxes(u, -1, -2)))
            fix = np.ones((len(best), 3))
            fix[:, 2] = d
            rot = np.swapaxes(vt, -1, -2) @ (fix[:, :, None] * np.swapaxes(u, -1, -2))
        return make_transform(rot, self._grid[best])

    # ------------------------------------------------------------------ public solves
    def solve(self, voltages, initial=None, check: bool = True) -> EMSolution:
        """Solve one pose.

        Args:
            voltages: (S, K) measured voltages (S coils, K transmitters).
            initial: (4, 4) warm start (e.g. the previous solution) or None for a cold start.
            check: validate the inputs (the tracker's hot loop passes False).

        Returns:
            EMSolution (quality = normalised residual).

        Raises:
            ShapeError: wrong shapes or non-finite inputs (with `check`).
        """
        if check:
            vm = check_shape(voltages, "S K", name="voltages")
            if vm.shape != (self.sensor.n_coils, self.generator.n_coils):
                raise ShapeError(
                    f"voltages: expected shape ({self.sensor.n_coils}, {self.generator.n_coils}), got {vm.shape}"
                )
            if initial is not None:
                initial = check_shape(initial, "4 4", name="initial")
        else:
            vm = voltages
        cold = initial is None
        seeds = self.grid_candidates(vm) if cold else initial[None]
        if self.method == "scipy":
            sols = [self._solve_scipy(vm, s) for s in seeds]
            k = int(np.argmin([s[2] for s in sols]))
            t, rot, cost, conv, it = sols[k]
        elif not cold:
            t, rot, cost, conv, it = self._lm_one(seeds[0, :3, 3], seeds[0, :3, :3], vm, self._weights(vm))
        else:
            nb = len(seeds)
            t, rot, cost, conv, it = self._lm(
                seeds[:, :3, 3].copy(), seeds[:, :3, :3].copy(), np.broadcast_to(vm, (nb,) + vm.shape),
                np.broadcast_to(self._weights(vm), (nb,) + vm.shape), tol_mm=self.tol_mm * 1e-2,
            )  # (a cold start is rare and dominated by the grid: converge tighter)
            k = int(np.nanargmin(np.where(np.isfinite(cost), cost, np.inf))) if np.any(np.isfinite(cost)) else 0
            t, rot, cost, conv, it = t[k], rot[k], cost[k], conv[k], it[k]
        pose = self._canonical(t, rot)
        ok = bool(conv) and math.isfinite(cost) and bool(np.isfinite(pose).all())
        return EMSolution(pose, math.sqrt(cost / max(self.n_meas - self.dof, 1)), ok, int(it), cold)

    def solve_batch(self, voltages, initial) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Many independent warm-started solves at once (vectorised LM).

        Args:
            voltages: (N, S, K) measured voltages.
            initial: (N, 4, 4) warm starts.

        Returns:
            tracker_from_sensor (N, 4, 4), quality (N,), converged (N,) bool.
        """
        vm = check_shape(voltages, "N S K", name="voltages")
        init = check_shape(initial, "N 4 4", name="initial")
        if len(init) != len(vm):
            raise ShapeError(f"initial: expected {len(vm)} poses to match voltages, got {len(init)}")
        t, rot, cost, conv, _ = self._lm(init[:, :3, 3].copy(), init[:, :3, :3].copy(), vm, self._weights(vm))
        return self._canonical(t, rot), self._quality(cost), conv & np.isfinite(cost)

    # ------------------------------------------------------------------ scipy reference
    def _solve_scipy(self, vm: np.ndarray, seed: np.ndarray):
        from scipy.optimize import least_squares

        t0, r0 = seed[:3, 3].copy(), seed[:3, :3].copy()
        wts = self._weights(vm)
        basis = r0[:, :2] if self.dof == 5 else np.eye(3)

        def pose(x):
            return t0 + x[:3], exp_so3(basis @ x[3:]) @ r0

        def fun(x):
            t, rot = pose(x)
            volt, _, _ = self._model_jac(t[None], rot[None])
            return ((volt[0] - vm) * wts).ravel()

        def jac(x):
            t, rot = pose(x)
            _, jt, jw = self._model_jac(t[None], rot[None])
            jl = _left_jacobian_so3(basis @ x[3:]) @ basis
            jrot = np.einsum("skj,jb->skb", jw[0], jl)
            return (np.concatenate([jt[0], jrot], axis=-1) * wts[..., None]).reshape(self.n_meas, -1)

        x0 = np.zeros(3 + basis.shape[1])
        res = least_squares(fun, x0, jac=jac, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=200)
        t, rot = pose(res.x)
        return t, rot, float(2.0 * res.cost), bool(res.success), int(res.nfev)
