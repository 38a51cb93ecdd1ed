"""The 3-chamber pneumatic silicone continuum robot of thesis section 3.3.1, in constant curvature.

Chain (Webster & Jones 2010, "Design and kinematic modeling of constant curvature continuum robots"):

    chamber pressures p (kPa) -> chamber axial strains e (actuator-specific map, with hysteresis)
      -> chamber lengths l_i = L0 (1 + e_i) -> arc (curvature kappa 1/mm, bending-plane angle phi, length L)
      -> base_from_tip (4, 4) and the backbone frames base_from_backbone(s) along the arc.

Robot-independent map (arc -> pose), singular-free at kappa = 0: with theta = kappa s,

    p(s) = [cos(phi) (1 - cos theta) / kappa, sin(phi) (1 - cos theta) / kappa, sin(theta) / kappa]
         = s [cos(phi) theta/2 sinc^2(theta/2), sin(phi) theta/2 sinc^2(theta/2), sinc(theta)]   (no 1/kappa)
    R(s) = Rz(phi) Ry(theta) Rz(-phi) Rz(twist s / L)

Robot-specific map (lengths -> arc) for chambers at radius d and angles a_i (sum of unit vectors = 0):
l_i = L (1 - kappa d cos(a_i - phi)) gives L = mean(l), and kappa d L (cos phi, sin phi) = -(2/n) sum l_i (cos a_i, sin a_i).
An inflated chamber lengthens, so the robot bends away from it.

Base frame: origin at the centre of the fixed base plate, +z along the unbent axis towards the tip (the thesis's
"downward positive" when the robot hangs), +x towards chamber 0. Tip frame: the end plate centre, same axes as
the backbone frame at s = L; the tip camera looks along the tip's +z (OpenCV camera axes).

The model mismatch a real robot has (options of `SoftRobot`, all off by default except what `realistic()` sets):
gravity sag and a tip load (a first-order moment correction of the curvature, so the arc the pressures imply is not
the arc the body takes), chamber hysteresis (a play operator on each chamber's strain), a fabrication twist, and
base motion (the mount moves; nothing on the body can sense it). The fibre strain is computed from the *actual*
deformed body, so a learned model sees what a formula from pressures does not.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from endoar.checks import check_shape
from endoar.errors import ShapeError

__all__ = [
    "RobotGeometry",
    "Arc",
    "ChamberActuator",
    "PlayHysteresis",
    "SoftRobot",
    "RobotState",
    "arc_from_chamber_lengths",
    "chamber_lengths_from_arc",
    "backbone_from_arc",
    "base_from_tip",
    "GRAVITY_MM_S2",
]

GRAVITY_MM_S2 = 9806.65


@dataclass(frozen=True)
class RobotGeometry:
    """Dimensions of the thesis's robot (section 3.3.1, Fig. 3.5).

    Attributes:
        outer_radius_mm: body radius (outer diameter 20 mm).
        length_mm: bendable length at rest, L0.
        chamber_radius_mm: distance of the chamber centres from the axis, d.
        chamber_angles_rad: (3,) angular positions of the chambers about +z of the base (120 deg apart).
        density_g_mm3: silicone density (Ecoflex 30: 1.07 g/cm^3).
        tip_mass_g: end plate + camera + LED board.
        bending_stiffness_nmm2: effective EI of the body, N mm^2 (fibre-reinforced silicone; sets gravity sag).
    """

    outer_radius_mm: float = 10.0
    length_mm: float = 90.0
    chamber_radius_mm: float = 5.1
    chamber_angles_rad: tuple[float, float, float] = (0.0, 2 * np.pi / 3, 4 * np.pi / 3)
    density_g_mm3: float = 1.07e-3
    tip_mass_g: float = 6.0
    bending_stiffness_nmm2: float = 6000.0

    @property
    def body_mass_g(self) -> float:
        return float(self.density_g_mm3 * np.pi * self.outer_radius_mm**2 * self.length_mm)


@dataclass(frozen=True)
class Arc:
    """Constant-curvature configuration. curvature_per_mm >= 0; bending_plane_rad in (-pi, pi]; length_mm > 0;
    twist_rad: total rotation of the end plate about the backbone (0 for a twist-free body)."""

    curvature_per_mm: float
    bending_plane_rad: float
    length_mm: float
    twist_rad: float = 0.0

    @property
    def bending_angle_rad(self) -> float:
        return self.curvature_per_mm * self.length_mm

    @property
    def curvature_vector_per_mm(self) -> np.ndarray:
        """(2,) kappa (cos phi, sin phi) in the base x-y plane: the continuous (non-wrapping) form."""
        return self.curvature_per_mm * np.array([np.cos(self.bending_plane_rad), np.sin(self.bending_plane_rad)])

    @classmethod
    def from_curvature_vector(cls, kappa_xy, length_mm: float, twist_rad: float = 0.0) -> "Arc":
        kx, ky = (float(v) for v in kappa_xy)
        return cls(float(np.hypot(kx, ky)), float(np.arctan2(ky, kx)), float(length_mm), float(twist_rad))


def _sinc(x):
    return np.sinc(np.asarray(x) / np.pi)  # sin(x)/x, exact 1 at 0


def backbone_from_arc(arc: Arc, s_mm) -> np.ndarray:
    """Backbone frames along the arc, singular-free at zero curvature.

    Args:
        arc: the configuration.
        s_mm: (M,) arc lengths in [0, arc.length_mm] (values outside extrapolate the arc).

    Returns:
        (M, 4, 4) base_from_backbone, mm: z along the backbone tangent, x/y carried without twist except the
        linearly distributed `arc.twist_rad`.
    """
    s = np.atleast_1d(np.asarray(s_mm, dtype=np.float64))
    theta = arc.curvature_per_mm * s
    c, sn = np.cos(arc.bending_plane_rad), np.sin(arc.bending_plane_rad)
    lateral = s * (theta / 2) * _sinc(theta / 2) ** 2  # (1 - cos theta)/kappa without the division
    axial = s * _sinc(theta)  # sin(theta)/kappa
    pos = np.stack([c * lateral, sn * lateral, axial], axis=-1)
    twist = arc.twist_rad * s / arc.length_mm
    rot = _rot_z(np.full_like(s, arc.bending_plane_rad)) @ _rot_y(theta) @ _rot_z(twist - arc.bending_plane_rad)
    out = np.zeros(s.shape + (4, 4))
    out[:, :3, :3] = rot
    out[:, :3, 3] = pos
    out[:, 3, 3] = 1.0
    return out


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (n, 3) arrays (np.cross's axis handling costs more than the product here)."""
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
                     a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


def _rot_z(a) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    out = np.zeros(np.shape(a) + (3, 3))
    out[..., 0, 0], out[..., 0, 1], out[..., 1, 0], out[..., 1, 1], out[..., 2, 2] = c, -s, s, c, 1.0
    return out


def _rot_y(a) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    out = np.zeros(np.shape(a) + (3, 3))
    out[..., 0, 0], out[..., 0, 2], out[..., 2, 0], out[..., 2, 2], out[..., 1, 1] = c, s, -s, c, 1.0
    return out


def base_from_tip(arc: Arc) -> np.ndarray:
    """(4, 4) base_from_tip of the arc, mm."""
    return backbone_from_arc(arc, [arc.length_mm])[0]


def chamber_lengths_from_arc(arc: Arc, geometry: RobotGeometry = RobotGeometry()) -> np.ndarray:
    """(3,) chamber lengths, mm, of a constant-curvature body: l_i = L (1 - kappa d cos(a_i - phi))."""
    a = np.asarray(geometry.chamber_angles_rad)
    return arc.length_mm * (1 - arc.curvature_per_mm * geometry.chamber_radius_mm * np.cos(a - arc.bending_plane_rad))


def arc_from_chamber_lengths(lengths_mm, geometry: RobotGeometry = RobotGeometry()) -> Arc:
    """Inverse of `chamber_lengths_from_arc` (Webster & Jones 2010 for three tubes, any equal spacing).

    Args:
        lengths_mm: (3,) chamber lengths, mm, all > 0.

    Raises:
        ShapeError: wrong shape, non-finite or non-positive lengths.
    """
    lengths = check_shape(lengths_mm, "3", name="lengths_mm")
    if np.any(lengths <= 0):
        raise ShapeError(f"lengths_mm: expected positive chamber lengths, got {lengths.tolist()}")
    a = np.asarray(geometry.chamber_angles_rad)
    n = len(a)
    length = float(lengths.mean())
    v = -(2.0 / n) * np.array([np.sum(lengths * np.cos(a)), np.sum(lengths * np.sin(a))])
    kappa_xy = v / (geometry.chamber_radius_mm * length)
    return Arc.from_curvature_vector(kappa_xy, length)


@dataclass(frozen=True)
class ChamberActuator:
    """Pressure -> free axial strain of one chamber: strain-softening silicone under a fibre-reinforced wall.

    e(p) = compliance p (1 + softening p), p in kPa (gauge, >= 0). Defaults: a 60 deg bend from one chamber at
    about 40 kPa (typical of Ecoflex-30 three-chamber actuators of this size). `ballooning_per_kpa` is the hoop
    strain of the outer wall over a pressurised chamber (radial bulge / radius).
    """

    compliance_per_kpa: float = 1.6e-3
    softening_per_kpa: float = 0.012
    max_pressure_kpa: float = 60.0
    ballooning_per_kpa: float = 4.0e-4

    def strain(self, pressures_kpa) -> np.ndarray:
        p = np.clip(np.asarray(pressures_kpa, dtype=np.float64), 0.0, self.max_pressure_kpa)
        return self.compliance_per_kpa * p * (1 + self.softening_per_kpa * p)


@dataclass
class PlayHysteresis:
    """Play (backlash) operator per chamber: the output follows the input only once it is `width` away.

    The elementary operator of the Prandtl-Ishlinskii model, a standard description of rate-independent
    hysteresis in pneumatic soft actuators. Stateful: feed samples in time order.
    """

    width: float
    state: np.ndarray | None = None

    def __call__(self, x) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        if self.width <= 0:
            return x.copy()
        if self.state is None:
            self.state = x.copy()
        self.state = np.clip(self.state, x - self.width / 2, x + self.width / 2)
        return self.state.copy()


@dataclass(frozen=True, eq=False)
class RobotState:
    """Everything about the robot at one instant (ground truth).

    Attributes:
        pressures_kpa: (3,) commanded chamber pressures.
        chamber_strain: (3,) chamber axial strains after hysteresis.
        commanded_arc: the arc the chamber lengths imply (what a kinematic formula from pressures gives).
        arc: the arc the body actually takes (after gravity / tip load).
        base_from_tip: (4, 4) mm, actual.
        world_from_base: (4, 4) mm (base motion; identity when the mount is fixed).
        world_from_tip: (4, 4) mm.
        hoop_strain_per_chamber: (3,) outer-wall hoop strain over each chamber from ballooning.
    """

    pressures_kpa: np.ndarray
    chamber_strain: np.ndarray
    commanded_arc: Arc
    arc: Arc
    base_from_tip: np.ndarray
    world_from_base: np.ndarray
    world_from_tip: np.ndarray
    hoop_strain_per_chamber: np.ndarray


def _no_base_motion(t_s: float) -> np.ndarray:
    return np.eye(4)


@dataclass
class SoftRobot:
    """The robot with its model mismatch. `state(pressures_kpa, t_s)` is stateful only through hysteresis.

    Attributes:
        geometry: dimensions.
        actuator: pressure -> chamber strain.
        gravity_base: (3,) gravity direction in the base frame (unit), or None for no gravity.
            Default +z: the thesis's robot hangs tip-down, so gravity sags a bent robot back to vertical.
        tip_load_n: (3,) extra force on the tip in the base frame, N.
        hysteresis_width: play width on each chamber's strain (0 = none).
        twist_rad_per_kpa: (3,) fabrication twist per chamber pressure (0 = twist-free).
        world_from_base_at: t_s -> (4, 4) base motion; identity by default.
        sag_iterations: fixed-point iterations of the gravity correction.
    """

    geometry: RobotGeometry = field(default_factory=RobotGeometry)
    actuator: ChamberActuator = field(default_factory=ChamberActuator)
    gravity_base: tuple[float, float, float] | None = None
    tip_load_n: tuple[float, float, float] = (0.0, 0.0, 0.0)
    hysteresis_width: float = 0.0
    twist_rad_per_kpa: tuple[float, float, float] = (0.0, 0.0, 0.0)
    world_from_base_at: object = _no_base_motion
    sag_iterations: int = 3
    _hysteresis: PlayHysteresis = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self._hysteresis = PlayHysteresis(self.hysteresis_width)

    @classmethod
    def realistic(cls, **overrides) -> "SoftRobot":
        """The default twin: hanging under gravity, 0.5 % strain play, a small fabrication twist."""
        kwargs = dict(gravity_base=(0.0, 0.0, 1.0), hysteresis_width=0.005, twist_rad_per_kpa=(1.5e-3, -0.5e-3, -1.0e-3))
        kwargs.update(overrides)
        return cls(**kwargs)

    def reset(self) -> None:
        """Forget the hysteresis state."""
        self._hysteresis = PlayHysteresis(self.hysteresis_width)

    def _sagged(self, arc: Arc) -> Arc:
        """First-order gravity / tip-load correction: the mean external moment along the backbone over EI adds
        curvature in the base x-y plane (small-deflection beam theory on top of the pneumatic arc)."""
        g = self.geometry
        load = np.asarray(self.tip_load_n, dtype=np.float64)
        if self.gravity_base is None and not np.any(load):
            return arc
        gravity = np.zeros(3) if self.gravity_base is None else np.asarray(self.gravity_base, dtype=np.float64)
        gravity = gravity / max(np.linalg.norm(gravity), 1e-12) if np.any(gravity) else gravity
        n = 16
        s = (np.arange(n) + 0.5) / n * arc.length_mm  # segment midpoints
        seg_weight_n = (g.body_mass_g / n) * 1e-3 * GRAVITY_MM_S2 * 1e-3  # g -> kg, mm/s^2 -> m/s^2 (N)
        tip_weight_n = g.tip_mass_g * 1e-6 * GRAVITY_MM_S2
        kappa_cmd = arc.curvature_vector_per_mm
        current = arc
        for _ in range(self.sag_iterations):
            frames = backbone_from_arc(current, np.concatenate([s, [current.length_mm]]))
            pts = frames[:, :3, 3]
            tip = pts[-1]
            mid = pts[:-1]
            # moment at each midpoint from everything distal to it: segments j > i and the tip
            distal_sum = np.cumsum(mid[::-1], axis=0)[::-1] - mid  # sum_{j>i} p_j
            count = (n - 1 - np.arange(n))[:, None]
            moment = _cross(distal_sum - count * mid, np.broadcast_to(seg_weight_n * gravity, mid.shape))
            moment += _cross(tip - mid, np.broadcast_to(tip_weight_n * gravity + load, mid.shape))
            # keep the bending part (local x/y), drop torsion; back to base axes
            rot = frames[:-1, :3, :3]
            local = np.einsum("nji,nj->ni", rot, moment)
            local[:, 2] = 0.0
            mean_moment = np.einsum("nij,nj->i", rot, local) / n
            # angular rate of the frames = kappa (-sin phi, cos phi, 0) and M = EI x rate, so d(kappa_xy) = (M_y, -M_x)/EI
            delta = np.array([mean_moment[1], -mean_moment[0]]) / g.bending_stiffness_nmm2
            current = Arc.from_curvature_vector(kappa_cmd + delta, arc.length_mm, arc.twist_rad)
        return current

    def state(self, pressures_kpa, t_s: float = 0.0) -> RobotState:
        """The robot at commanded pressures (and time t_s, for base motion).

        Args:
            pressures_kpa: (3,) chamber gauge pressures, kPa, finite.

        Raises:
            ShapeError: wrong shape or non-finite pressures.
        """
        p = check_shape(pressures_kpa, "3", name="pressures_kpa")
        strain = self._hysteresis(self.actuator.strain(p))
        lengths = self.geometry.length_mm * (1 + strain)
        commanded = arc_from_chamber_lengths(lengths, self.geometry)
        twist = float(np.dot(self.twist_rad_per_kpa, np.clip(p, 0, self.actuator.max_pressure_kpa)))
        commanded = replace(commanded, twist_rad=twist)
        actual = self._sagged(commanded)
        b_from_tip = base_from_tip(actual)
        w_from_base = np.asarray(self.world_from_base_at(t_s), dtype=np.float64)
        hoop = self.actuator.ballooning_per_kpa * np.clip(p, 0, self.actuator.max_pressure_kpa)
        return RobotState(p, strain, commanded, actual, b_from_tip, w_from_base, w_from_base @ b_from_tip, hoop)
