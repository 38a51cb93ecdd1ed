"""Fusing the camera's (VO/SLAM) pose with the FBG model's pose: the thesis's gate (eq. 3.18) done on SE(3), and an
error-state Kalman filter on SE(3) as the principled alternative.

Thesis eq. 3.18 blends z_c (camera) and z_w (FBG) by the camera's re-projection error e_s:

    z = z_c                                     e_s <= E_L
    z = K_S (e_s - E_L) z_w + [1 - K_S (e_s - E_L)] z_c      E_L < e_s < E_U
    z = z_w                                     e_s >= E_U

The thesis prints a minus before the second term (a sign slip: with it the blend is not a convex combination and
jumps at both boundaries); we use the convex blend with K_S = 1 / (E_U - E_L), so z is continuous at E_L and E_U.
Position is blended linearly; rotation by SLERP on SO(3) (never by averaging quaternion components). A frame with
no camera pose (tracking lost) counts as e_s = inf.

`PoseFilter` (error-state Kalman filter): nominal state (R, p, angular and linear velocity, world frame) plus the
offset B = (B_R, b_p) of a *biased* source (the FBG model: it cannot see the robot's base move, and its
temperature and model drift are slow), error state (dtheta, dp, domega, dv, dbeta_R, dbeta_p) in R^18 with a
constant-velocity model driven by white acceleration and a random-walk offset. Each source is a pose measurement
with its own 6x6 covariance (rotation vector, rad; position, mm); an unbiased one (the camera) measures (R, p), a
biased one measures (B_R R, p + b_p). So while the camera sees, the filter learns the FBG model's current offset,
and while it does not, the FBG pose carries the pose on with that offset held (its uncertainty growing at the
random-walk rate); with only the biased source the offset is unobservable and stays at its prior. Innovations outside the
chi-square gate (6 dof, 99.9 % by default) are rejected and counted; the output carries its covariance, so a
caller sees a confidence that decays while no measurement arrives (never a silently stale pose).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation, Slerp
from scipy.stats import chi2

from endoar.geometry.transforms import check_transform

__all__ = ["gate_weight", "blend_poses", "ThesisGate", "FusedPose", "PoseFilter", "FilterOutput"]


def gate_weight(reproj_error_px: float, lower_px: float = 1.4, upper_px: float = 3.0) -> float:
    """FBG weight a in [0, 1] of eq. 3.18 (sign fixed): 0 at e_s <= E_L, 1 at e_s >= E_U, linear between.

    NaN / inf (no camera pose) gives 1.
    """
    if not upper_px > lower_px:
        raise ValueError(f"upper_px: expected > lower_px = {lower_px}, got {upper_px}")
    e = float(reproj_error_px)
    if not np.isfinite(e):
        return 1.0
    return float(np.clip((e - lower_px) / (upper_px - lower_px), 0.0, 1.0))


def blend_poses(camera_pose: np.ndarray, fbg_pose: np.ndarray, fbg_weight: float) -> np.ndarray:
    """(1 - a) camera + a fbg on SE(3): translations linearly, rotations by SLERP. Returns (4, 4)."""
    a = float(np.clip(fbg_weight, 0.0, 1.0))
    c = check_transform(camera_pose, "camera_pose")
    w = check_transform(fbg_pose, "fbg_pose")
    if a == 0.0:
        return c.copy()
    if a == 1.0:
        return w.copy()
    rot = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([c[:3, :3], w[:3, :3]])))([a]).as_matrix()[0]
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = (1 - a) * c[:3, 3] + a * w[:3, 3]
    return out


@dataclass(frozen=True, eq=False)
class FusedPose:
    """One fused pose.

    Attributes:
        t_ns: time of the pose.
        world_from_tip: (4, 4) mm, or all-NaN when no source has a pose.
        source: "camera", "fbg", "blend", "filter" or "none".
        fbg_weight: the gate's a (eq. 3.18), NaN for the filter.
        position_std_mm: 1-sigma position uncertainty when known (NaN otherwise).
    """

    t_ns: int
    world_from_tip: np.ndarray
    source: str
    fbg_weight: float
    position_std_mm: float = float("nan")

    @property
    def ok(self) -> bool:
        return self.source != "none"


@dataclass
class ThesisGate:
    """Eq. 3.18 with the sign fixed: the camera pose while its re-projection error is small, the FBG pose when it
    is large or the camera has none, a SLERP blend between.

    Attributes:
        lower_px: E_L (thesis: updates stop above 1.4 px; we gate from the same value).
        upper_px: E_U.
    """

    lower_px: float = 1.4
    upper_px: float = 3.0

    def __call__(self, t_ns: int, camera_pose: np.ndarray | None, reproj_error_px: float,
                 fbg_pose: np.ndarray | None, fbg_std_mm: float = float("nan")) -> FusedPose:
        have_camera = camera_pose is not None and np.all(np.isfinite(camera_pose))
        have_fbg = fbg_pose is not None and np.all(np.isfinite(fbg_pose))
        a = gate_weight(reproj_error_px if have_camera else np.inf, self.lower_px, self.upper_px)
        if not have_fbg:
            if not have_camera:
                return FusedPose(int(t_ns), np.full((4, 4), np.nan), "none", float("nan"))
            return FusedPose(int(t_ns), np.asarray(camera_pose, dtype=np.float64).copy(), "camera", 0.0)
        if not have_camera or a == 1.0:
            return FusedPose(int(t_ns), np.asarray(fbg_pose, dtype=np.float64).copy(), "fbg", 1.0, float(fbg_std_mm))
        if a == 0.0:
            return FusedPose(int(t_ns), np.asarray(camera_pose, dtype=np.float64).copy(), "camera", 0.0)
        return FusedPose(int(t_ns), blend_poses(camera_pose, fbg_pose, a), "blend", a)


@dataclass(frozen=True, eq=False)
class FilterOutput:
    """The filter's pose at a time, with its covariance (6x6: rotation vector rad, position mm)."""

    t_ns: int
    world_from_tip: np.ndarray
    covariance: np.ndarray
    accepted: bool | None = None  # for an update: passed the chi-square gate
    nis: float = float("nan")  # normalised innovation squared of the update

    @property
    def position_std_mm(self) -> float:
        return float(np.sqrt(np.trace(self.covariance[3:, 3:]) / 3))


def _so3_exp(v: np.ndarray) -> np.ndarray:
    return Rotation.from_rotvec(v).as_matrix()


def _so3_log(r: np.ndarray) -> np.ndarray:
    return Rotation.from_matrix(r).as_rotvec()


@dataclass
class PoseFilter:
    """Error-state Kalman filter on SE(3) with a constant-velocity model (see the module docstring).

    Attributes:
        accel_noise_mm_s2: white linear acceleration spectral density, mm/s^2 (process noise).
        angular_accel_noise_rad_s2: white angular acceleration, rad/s^2.
        gate_probability: chi-square gate of updates (6 dof).
        initial_position_std_mm, initial_rotation_std_rad, initial_velocity_std_mm_s: the prior at the first update.
    """

    accel_noise_mm_s2: float = 200.0
    angular_accel_noise_rad_s2: float = 3.0
    gate_probability: float = 0.999
    initial_position_std_mm: float = 5.0
    initial_rotation_std_rad: float = 0.1
    initial_velocity_std_mm_s: float = 20.0
    bias_noise_mm_sqrt_s: float = 0.5
    bias_noise_rad_sqrt_s: float = 0.01
    initial_bias_std_mm: float = 1.0
    initial_bias_std_rad: float = 0.01
    rejected: int = 0
    accepted: int = 0
    _rot: np.ndarray | None = field(default=None, repr=False)
    _pos: np.ndarray = field(default_factory=lambda: np.zeros(3), repr=False)
    _omega: np.ndarray = field(default_factory=lambda: np.zeros(3), repr=False)
    _vel: np.ndarray = field(default_factory=lambda: np.zeros(3), repr=False)
    _bias_rot: np.ndarray = field(default_factory=lambda: np.eye(3), repr=False)
    _bias_pos: np.ndarray = field(default_factory=lambda: np.zeros(3), repr=False)
    _cov: np.ndarray = field(default_factory=lambda: np.eye(18), repr=False)
    _t_ns: int | None = field(default=None, repr=False)

    @property
    def bias(self) -> np.ndarray:
        """(4, 4) the biased source's current offset: its pose = bias_rot R, p + bias_pos (identity before any)."""
        out = np.eye(4)
        out[:3, :3], out[:3, 3] = self._bias_rot, self._bias_pos
        return out

    @property
    def initialised(self) -> bool:
        return self._rot is not None

    @property
    def gate_threshold(self) -> float:
        return float(chi2.ppf(self.gate_probability, 6))

    def reset(self) -> None:
        self._rot, self._t_ns = None, None
        self._omega, self._vel = np.zeros(3), np.zeros(3)
        self._bias_rot, self._bias_pos = np.eye(3), np.zeros(3)

    def _initialise(self, t_ns: int, pose: np.ndarray, cov: np.ndarray) -> None:
        self._rot, self._pos = pose[:3, :3].copy(), pose[:3, 3].copy()
        self._omega, self._vel = np.zeros(3), np.zeros(3)
        self._bias_rot, self._bias_pos = np.eye(3), np.zeros(3)
        p = np.zeros((18, 18))
        p[:6, :6] = cov
        p[6:9, 6:9] = np.eye(3) * (self.initial_rotation_std_rad * 5) ** 2
        p[9:12, 9:12] = np.eye(3) * self.initial_velocity_std_mm_s**2
        p[12:15, 12:15] = np.eye(3) * self.initial_bias_std_rad**2
        p[15:18, 15:18] = np.eye(3) * self.initial_bias_std_mm**2
        self._cov = p
        self._t_ns = int(t_ns)

    def predict(self, t_ns: int) -> FilterOutput | None:
        """Propagate to t_ns (no-op backwards); None before the first measurement."""
        if self._rot is None:
            return None
        dt = (int(t_ns) - self._t_ns) * 1e-9
        if dt > 0:
            self._rot = _so3_exp(self._omega * dt) @ self._rot
            self._pos = self._pos + self._vel * dt
            f = np.eye(18)
            f[0:3, 6:9] = np.eye(3) * dt
            f[3:6, 9:12] = np.eye(3) * dt
            q = np.zeros((18, 18))
            q[12:15, 12:15] = np.eye(3) * self.bias_noise_rad_sqrt_s**2 * dt
            q[15:18, 15:18] = np.eye(3) * self.bias_noise_mm_sqrt_s**2 * dt
            qa, qw = self.accel_noise_mm_s2**2, self.angular_accel_noise_rad_s2**2
            # discrete white-acceleration (piecewise) noise for [angle, omega] and [pos, vel]
            for (i0, i1), qq in (((0, 6), qw), ((3, 9), qa)):
                q[i0:i0 + 3, i0:i0 + 3] += np.eye(3) * qq * dt**3 / 3
                q[i0:i0 + 3, i1:i1 + 3] += np.eye(3) * qq * dt**2 / 2
                q[i1:i1 + 3, i0:i0 + 3] += np.eye(3) * qq * dt**2 / 2
                q[i1:i1 + 3, i1:i1 + 3] += np.eye(3) * qq * dt
            self._cov = f @ self._cov @ f.T + q
            self._cov = 0.5 * (self._cov + self._cov.T)
            self._t_ns = int(t_ns)
        return self.output()

    def output(self) -> FilterOutput | None:
        if self._rot is None:
            return None
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = self._rot, self._pos
        return FilterOutput(self._t_ns, pose, self._cov[:6, :6].copy())

    def update(self, t_ns: int, pose, covariance, biased: bool = False) -> FilterOutput:
        """Fuse one pose measurement (4, 4) with its (6, 6) covariance (rotation vector rad, position mm), world frame
        (rotation error applied on the left: R_true = exp(dtheta) R). `biased`: the source sees the pose through
        the slowly drifting offset the filter estimates (the FBG model), else it sees the pose itself (the camera)."""
        z = check_transform(pose, "pose")
        r_cov = np.asarray(covariance, dtype=np.float64)
        if r_cov.shape != (6, 6) or not np.all(np.isfinite(r_cov)):
            raise ValueError(f"covariance: expected a finite (6, 6) matrix, got shape {r_cov.shape}")
        if self._rot is None:
            self._initialise(t_ns, z, r_cov)
            self.accepted += 1
            return FilterOutput(int(t_ns), z.copy(), r_cov.copy(), True, 0.0)
        self.predict(t_ns)
        h = np.zeros((6, 18))
        h[:, :6] = np.eye(6)
        if biased:  # z_R = B_R R, z_p = p + b_p; left errors: exp(dbeta) B exp(dtheta) R = exp(dbeta + B dtheta) B R
            innovation = np.concatenate([_so3_log(z[:3, :3] @ (self._bias_rot @ self._rot).T),
                                         z[:3, 3] - self._pos - self._bias_pos])
            h[0:3, 0:3] = self._bias_rot
            h[:, 12:18] = np.eye(6)
        else:
            innovation = np.concatenate([_so3_log(z[:3, :3] @ self._rot.T), z[:3, 3] - self._pos])
        s = h @ self._cov @ h.T + r_cov
        nis = float(innovation @ np.linalg.solve(s, innovation))
        if nis > self.gate_threshold:
            self.rejected += 1
            out = self.output()
            return FilterOutput(out.t_ns, out.world_from_tip, out.covariance, False, nis)
        gain = np.linalg.solve(s, h @ self._cov).T  # P H^T S^-1 (S symmetric)
        dx = gain @ innovation
        self._rot = _so3_exp(dx[0:3]) @ self._rot
        self._pos = self._pos + dx[3:6]
        self._omega = self._omega + dx[6:9]
        self._vel = self._vel + dx[9:12]
        self._bias_rot = _so3_exp(dx[12:15]) @ self._bias_rot
        self._bias_pos = self._bias_pos + dx[15:18]
        ikh = np.eye(18) - gain @ h
        self._cov = ikh @ self._cov @ ikh.T + gain @ r_cov @ gain.T  # Joseph form
        self._cov = 0.5 * (self._cov + self._cov.T)
        self.accepted += 1
        out = self.output()
        return FilterOutput(out.t_ns, out.world_from_tip, out.covariance, True, nis)
