"""Hand-eye calibration of a tracked endoscope, AX = XB (thesis section 2.3.2, eqs. 2.15-2.20).

Frames and the chain. For each of N views:
    A_i = tracker_from_sensor[i]   (the tracked DRF / EM sensor, "hand")
    B_i = camera_from_pattern[i]   (the calibration pattern seen by the camera, "eye": extrinsics)
    X   = sensor_from_camera       (the unknown, constant)
The pattern does not move in the tracker frame, so `tracker_from_pattern = A_i @ X @ B_i` is the same for
every view. Equating views i and j gives, with the motion pairs (all i < j)

    A_ij = inv(A_i) @ A_j  (sensor_i_from_sensor_j),   B_ij = B_i @ inv(B_j)  (camera_i_from_camera_j),
    A_ij @ X = X @ B_ij                                                                  (eq. 2.16)

Mapping to the thesis: eq. 2.15 writes `A = A_j A_i^-1`, `B = B_j^-1 B_i` with `A = ^wT_DRF`, `B = ^eT_p`.
Read as `A = DRF_from_world = inv(tracker_from_sensor)` and `B = pattern_from_eye = inv(camera_from_pattern)`,
that is our `A_ji`, `B_ji`: the same equation with i and j exchanged, and the thesis's X ("from the camera's
optical centre to the DRF") is our `sensor_from_camera`. Eqs. 2.17-2.18 are the rotation and translation
parts, `R_A R_X = R_X R_B` and `(R_A - I) t_X = R_X t_B - t_A`; eq. 2.20, `n_A = R_X n_B`, relates the axes.

Methods (all use every pair i < j, as OpenCV does):
    "tsai":  Tsai & Lenz 1989 (the thesis's method): modified Rodrigues vectors `P = 2 sin(theta/2) n`,
             `skew(P_A + P_B) P' = P_B - P_A` by least squares, `P_X = 2 P' / sqrt(1 + |P'|^2)`, then the
             translation of eq. 2.18 by least squares. Singular when X rotates by 180 deg.
    "park":  Park & Martin 1994: log map `alpha = log R_A`, `beta = log R_B`, `alpha = R_X beta`, R_X by
             the SVD (Kabsch) of `sum beta alpha^T`; translation as above.
    "daniilidis": Daniilidis 1999: unit dual quaternions, `a q_X = q_X b` gives 6 linear equations per pair in
             the 8 dual-quaternion coefficients; the 2-D null space of the stacked system (SVD) is fixed by
             the unit and orthogonality constraints. Rotation and translation are solved together.
    "refined": the best linear method (smallest median pair residual) refined by
             `scipy.optimize.least_squares` over all pairs with a robust loss (soft_l1 by default), residual
             per pair `[rotvec(E_ij) (rad), t(E_ij) / L]` with `E_ij = inv(A_ij X) (X B_ij)` and L a
             characteristic length: the ratio of the robust scales (median |component|) of the translation
             (mm) and rotation (rad) pair residuals at the initial estimate, so both parts are whitened by
             their own noise level (falls back to the median camera-to-pattern distance when the residuals
             vanish; in seeded simulations this data-driven L gave a 10 % lower rotation error than the
             camera-to-pattern distance alone, with equal translation error); then poses whose median pair residual is an outlier (above median + 3.5 * 1.4826 MAD
             of the per-pose scores, and > 2 x their median) are rejected and the fit is repeated
             (twice at most); `inlier_mask` reports the kept poses.

Residuals reported (over all pairs i < j of inlier poses): `rotation_residual_deg` = RMS of the rotation
angle of `E_ij = inv(A_ij X) (X B_ij)`, degrees; `translation_residual_mm` = RMS of `|t(E_ij)|`, mm.

Bootstrap (`bootstrap=K`): poses (inliers, for "refined") are resampled with replacement K times and
recalibrated with the same method ("refined" without the rejection step); `rotation_std_deg` is the RMS
angle of the replicates about their mean rotation, `translation_std_mm` = sqrt(mean |t_b - mean t|^2).
Replicates with degenerate motion are skipped.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from endoar.checks import check_shape
from endoar.errors import CalibrationError, EndoarError, ShapeError
from endoar.geometry.so3 import left_jacobian_inverse_so3, left_jacobian_so3, skew
from endoar.geometry.transforms import average_transforms, check_transform, invert_transform, make_transform

__all__ = [
    "HandEyeCalibration",
    "calibrate_handeye",
    "handeye_pair_residuals",
    "motion_pairs",
    "HANDEYE_METHODS",
]

logger = logging.getLogger(__name__)

HANDEYE_METHODS = ("tsai", "park", "daniilidis", "refined")
MIN_ROTATION_DEG = 0.5  # relative rotations below this carry no rotation information
MIN_AXIS_SPREAD_DEG = 1.0  # relative rotation axes closer than this to one line count as parallel
_REJECT_K = 3.5
_REJECT_ROUNDS = 2
_LOSSES = ("linear", "soft_l1", "huber", "cauchy", "arctan")


@dataclass(frozen=True)
class HandEyeCalibration:
    """Result of a hand-eye calibration.

    Attributes:
        sensor_from_camera: (4, 4) X, camera (optical centre) -> tracked sensor/DRF, mm.
        rotation_residual_deg: RMS rotation angle of `inv(A_ij X) X B_ij` over pairs of inlier poses, deg.
        translation_residual_mm: RMS translation of the same, mm.
        n_poses: number of poses given.
        method: "tsai", "park", "daniilidis" or "refined".
        rotation_std_deg: bootstrap RMS rotation spread of X, deg (None without bootstrap).
        translation_std_mm: bootstrap translation spread of X, mm (None without bootstrap).
        inlier_mask: (N,) bool, poses kept (all True except after "refined" rejection).
        tracker_from_pattern: (4, 4) mean of `A_i X B_i` over inliers, mm.
        n_bootstrap: bootstrap replicates that succeeded (0 when not run).
    """

    sensor_from_camera: np.ndarray
    rotation_residual_deg: float
    translation_residual_mm: float
    n_poses: int
    method: str
    rotation_std_deg: float | None
    translation_std_mm: float | None
    inlier_mask: np.ndarray
    tracker_from_pattern: np.ndarray
    n_bootstrap: int = 0

    @property
    def n_inliers(self) -> int:
        return int(np.count_nonzero(self.inlier_mask))

    def to_dict(self) -> dict:
        """JSON-ready plain lists and floats."""
        opt = lambda v: None if v is None else float(v)  # noqa: E731
        return {
            "sensor_from_camera": np.asarray(self.sensor_from_camera, dtype=float).tolist(),
            "rotation_residual_deg": float(self.rotation_residual_deg),
            "translation_residual_mm": float(self.translation_residual_mm),
            "n_poses": int(self.n_poses),
            "method": self.method,
            "rotation_std_deg": opt(self.rotation_std_deg),
            "translation_std_mm": opt(self.translation_std_mm),
            "n_bootstrap": int(self.n_bootstrap),
            "n_inliers": self.n_inliers,
            "inlier_mask": [bool(v) for v in self.inlier_mask],
            "tracker_from_pattern": np.asarray(self.tracker_from_pattern, dtype=float).tolist(),
        }


# ----------------------------------------------------------------------------------------------------------
# inputs, motions, residuals


def _check_pose_stack(x, name: str) -> np.ndarray:
    poses = check_shape(x, "N 4 4", name=name, finite=False)
    bad = ~np.all(np.isfinite(poses.reshape(len(poses), -1)), axis=1)
    if np.any(bad):
        raise CalibrationError(
            f"{name}: poses {np.flatnonzero(bad).tolist()} contain NaN/inf (tracking or detection lost?); "
            "drop those views before calibrating"
        )
    try:
        check_transform(poses, name=name)
    except EndoarError:
        for i, pose in enumerate(poses):
            try:
                check_transform(pose, name=f"{name}[{i}]")
            except EndoarError as err:
                raise CalibrationError(f"invalid pose: {err}") from err
    return poses


def _pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    i, j = np.triu_indices(n, k=1)
    return i, j


def motion_pairs(tracker_from_sensor, camera_from_pattern) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Relative motions of all pairs i < j.

    Args:
        tracker_from_sensor: (N, 4, 4) A_i, mm.
        camera_from_pattern: (N, 4, 4) B_i, mm.

    Returns:
        (A_ij, B_ij, pairs): (P, 4, 4) `inv(A_i) A_j` (sensor_i_from_sensor_j), (P, 4, 4) `B_i inv(B_j)`
        (camera_i_from_camera_j) and (P, 2) int indices, P = N (N - 1) / 2.
    """
    a = check_shape(tracker_from_sensor, "N 4 4", name="tracker_from_sensor")
    b = check_shape(camera_from_pattern, "N 4 4", name="camera_from_pattern")
    if len(a) != len(b):
        raise ShapeError(f"camera_from_pattern: expected {len(a)} poses like tracker_from_sensor, got {len(b)}")
    i, j = _pairs(len(a))
    return invert_transform(a[i]) @ a[j], b[i] @ invert_transform(b[j]), np.stack([i, j], axis=1)


def _log_rotation(r: np.ndarray) -> np.ndarray:
    """(P, 3) rotation vectors of (P, 3, 3) rotations; closed form, accurate away from 180 deg."""
    vee = 0.5 * np.stack([r[:, 2, 1] - r[:, 1, 2], r[:, 0, 2] - r[:, 2, 0], r[:, 1, 0] - r[:, 0, 1]], axis=1)
    s = np.linalg.norm(vee, axis=1)
    c = 0.5 * (np.trace(r, axis1=1, axis2=2) - 1.0)
    ang = np.arctan2(s, c)
    if np.any(ang > np.deg2rad(150.0)):  # the skew part loses the axis near pi
        return Rotation.from_matrix(r).as_rotvec()
    scale = np.where(s > 1e-12, ang / np.maximum(s, 1e-300), 1.0 + ang**2 / 6.0)
    return vee * scale[:, None]


def _pair_errors(aij: np.ndarray, bij: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation vectors (P, 3) rad and translations (P, 3) mm of E_ij = inv(A_ij X) (X B_ij)."""
    ax = aij @ x
    xb = x @ bij
    r_t = np.swapaxes(ax[:, :3, :3], 1, 2)
    r_e = r_t @ xb[:, :3, :3]
    t_e = np.einsum("pij,pj->pi", r_t, xb[:, :3, 3] - ax[:, :3, 3])
    return _log_rotation(r_e), t_e


def handeye_pair_residuals(tracker_from_sensor, camera_from_pattern, sensor_from_camera):
    """Residual of AX = XB for every pair i < j.

    Args:
        tracker_from_sensor: (N, 4, 4) A_i, mm.
        camera_from_pattern: (N, 4, 4) B_i, mm.
        sensor_from_camera: (4, 4) X, mm.

    Returns:
        (angle_rad, distance_mm, pairs): (P,) rotation angle and (P,) translation norm of
        `inv(A_ij X) X B_ij`, and (P, 2) pose indices.
    """
    x = check_transform(sensor_from_camera, name="sensor_from_camera")
    aij, bij, pairs = motion_pairs(tracker_from_sensor, camera_from_pattern)
    rv, t = _pair_errors(aij, bij, x)
    return np.linalg.norm(rv, axis=1), np.linalg.norm(t, axis=1), pairs


@dataclass(frozen=True)
class _Motions:
    """Motion pairs with their rotations as unit quaternions (x, y, z, w), w >= 0, computed once."""

    aij: np.ndarray  # (P, 4, 4)
    bij: np.ndarray  # (P, 4, 4)
    qa_xyzw: np.ndarray  # (P, 4)
    qb_xyzw: np.ndarray  # (P, 4)

    @classmethod
    def of(cls, aij: np.ndarray, bij: np.ndarray) -> "_Motions":
        return cls(aij, bij, _quat_xyzw_pos(aij), _quat_xyzw_pos(bij))

    def subset(self, keep: np.ndarray) -> "_Motions":
        return _Motions(self.aij[keep], self.bij[keep], self.qa_xyzw[keep], self.qb_xyzw[keep])


def _quat_xyzw_pos(m: np.ndarray) -> np.ndarray:
    q = Rotation.from_matrix(m[:, :3, :3]).as_quat()
    return np.where(q[:, 3:4] < 0, -q, q)


def _rotvec_from_quat(q_xyzw: np.ndarray) -> np.ndarray:
    """Rotation vectors (angle in [0, pi] times unit axis) of w >= 0 quaternions."""
    s = np.linalg.norm(q_xyzw[:, :3], axis=1)
    ang = 2.0 * np.arctan2(s, q_xyzw[:, 3])
    scale = np.where(s > 1e-12, ang / np.maximum(s, 1e-300), 2.0)
    return q_xyzw[:, :3] * scale[:, None]


def _check_motion(m: _Motions, what: str = "poses") -> None:
    """Raise CalibrationError for pure translation or parallel rotation axes."""
    angles = []
    for name, q in (("tracker_from_sensor", m.qa_xyzw), ("camera_from_pattern", m.qb_xyzw)):
        rv = _rotvec_from_quat(q)
        ang = np.linalg.norm(rv, axis=1)
        angles.append(ang)
        big = ang > np.deg2rad(MIN_ROTATION_DEG)
        if not np.any(big):
            raise CalibrationError(
                f"{name}: {what} differ by pure translation (largest relative rotation "
                f"{np.rad2deg(ang.max(initial=0.0)):.3g} deg < {MIN_ROTATION_DEG} deg); rotate the scope "
                "between views"
            )
        axes = rv[big] / ang[big, None]
        s = np.linalg.svd(axes, compute_uv=False)
        spread_deg = float(np.rad2deg(np.arctan2(s[1], s[0]))) if len(s) > 1 else 0.0
        if spread_deg < MIN_AXIS_SPREAD_DEG:
            raise CalibrationError(
                f"{name}: all relative rotation axes are parallel (spread {spread_deg:.3g} deg < "
                f"{MIN_AXIS_SPREAD_DEG} deg, e.g. rotations about one axis only); X is undetermined along "
                "that axis, rotate about at least two different axes"
            )
        if spread_deg < 5 * MIN_AXIS_SPREAD_DEG:
            logger.warning("%s: relative rotation axes nearly parallel (spread %.2f deg)", name, spread_deg)
    gap = np.median(np.abs(angles[0] - angles[1]))
    if gap > np.deg2rad(5.0):
        logger.warning(
            "relative rotation angles of tracker and camera motions differ by %.1f deg (median): check the "
            "conventions (tracker_from_sensor, camera_from_pattern) and the pairing of views",
            np.rad2deg(gap),
        )


# ----------------------------------------------------------------------------------------------------------
# linear solvers


def _translation_ls(aij: np.ndarray, bij: np.ndarray, r_x: np.ndarray) -> np.ndarray:
    """Eq. 2.18 stacked, (R_A - I) t_X = R_X t_B - t_A, by least squares.

    Each pair enters in both directions, (A_ij, B_ij) and (A_ji, B_ji) (OpenCV uses the latter): the two
    equations agree for an exact R_X but weigh the noise differently; using both makes the estimate
    independent of pair order (about 3 % lower median error than either alone in seeded simulations).
    """
    aji, bji = invert_transform(aij), invert_transform(bij)
    ra = np.concatenate([aij[:, :3, :3], aji[:, :3, :3]])
    ta = np.concatenate([aij[:, :3, 3], aji[:, :3, 3]])
    tb = np.concatenate([bij[:, :3, 3], bji[:, :3, 3]])
    c = (ra - np.eye(3)).reshape(-1, 3)
    d = (tb @ r_x.T - ta).reshape(-1)
    return np.linalg.lstsq(c, d, rcond=None)[0]


def _tsai(m: _Motions) -> np.ndarray:
    pa = 2.0 * m.qa_xyzw[:, :3]  # modified Rodrigues vector 2 sin(theta/2) n
    pb = 2.0 * m.qb_xyzw[:, :3]
    lhs = skew(pa + pb).reshape(-1, 3)
    rhs = (pb - pa).reshape(-1)
    p_prime = np.linalg.lstsq(lhs, rhs, rcond=None)[0]  # tan(theta_X / 2) n_X
    p = 2.0 * p_prime / np.sqrt(1.0 + p_prime @ p_prime)
    pp = p @ p
    r_x = (1.0 - pp / 2.0) * np.eye(3) + 0.5 * (np.outer(p, p) + np.sqrt(max(4.0 - pp, 0.0)) * skew(p))
    u, _, vt = np.linalg.svd(r_x)  # re-orthonormalise against round-off
    r_x = u @ vt
    return make_transform(r_x, _translation_ls(m.aij, m.bij, r_x))


def _park(m: _Motions) -> np.ndarray:
    alpha = _rotvec_from_quat(m.qa_xyzw)  # log R_A
    beta = _rotvec_from_quat(m.qb_xyzw)  # log R_B
    # alpha_k = R_X beta_k: orthogonal Procrustes (Kabsch) of sum beta alpha^T, with det(R_X) = +1.
    u, _, vt = np.linalg.svd(beta.T @ alpha)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    r_x = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return make_transform(r_x, _translation_ls(m.aij, m.bij, r_x))


def _qmul_wxyz(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    pw, pv = p[..., :1], p[..., 1:]
    qw, qv = q[..., :1], q[..., 1:]
    w = pw * qw - np.sum(pv * qv, axis=-1, keepdims=True)
    v = pw * qv + qw * pv + np.cross(pv, qv)
    return np.concatenate([w, v], axis=-1)


def _dual_quat_wxyz(m: np.ndarray, q_xyzw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Real and dual parts (scalar first) of the unit dual quaternions of (P, 4, 4) transforms."""
    real = np.concatenate([q_xyzw[:, 3:], q_xyzw[:, :3]], axis=1)
    t = np.concatenate([np.zeros((len(m), 1)), m[:, :3, 3]], axis=1)
    return real, 0.5 * _qmul_wxyz(t, real)


def _daniilidis(m: _Motions) -> np.ndarray:
    # Real parts with w >= 0 on both sides, so that the scalar parts agree (screw congruence).
    ar, ad = _dual_quat_wxyz(m.aij, m.qa_xyzw)
    br, bd = _dual_quat_wxyz(m.bij, m.qb_xyzw)
    a, b, a_d, b_d = ar[:, 1:], br[:, 1:], ad[:, 1:], bd[:, 1:]
    p = len(a)
    t = np.zeros((p, 6, 8))
    t[:, :3, 0] = a - b
    t[:, :3, 1:4] = skew(a + b)
    t[:, 3:, 0] = a_d - b_d
    t[:, 3:, 1:4] = skew(a_d + b_d)
    t[:, 3:, 4] = a - b
    t[:, 3:, 5:8] = skew(a + b)
    _, _, vt = np.linalg.svd(t.reshape(-1, 8), full_matrices=False)
    v1, v2 = vt[-2], vt[-1]
    u1, w1, u2, w2 = v1[:4], v1[4:], v2[:4], v2[4:]
    # q = l1 v1 + l2 v2 with real.dual = 0: the 2x2 quadratic form Q in (l1, l2) must vanish.
    qf = np.array([[u1 @ w1, 0.5 * (u1 @ w2 + u2 @ w1)], [0.5 * (u1 @ w2 + u2 @ w1), u2 @ w2]])
    mu, ev = np.linalg.eigh(qf)
    if mu[0] * mu[1] < 0:
        r = np.sqrt(-mu[0] / mu[1])
        cands = [ev[:, 0] + s * r * ev[:, 1] for s in (1.0, -1.0)]
    else:  # noise: no exact root, take the direction where the form is smallest
        cands = [ev[:, int(np.argmin(np.abs(mu)))]]
    best = None
    for lam in cands:
        lam = lam / np.linalg.norm(lam)
        real = lam[0] * u1 + lam[1] * u2
        val = real @ real
        if best is None or val > best[0]:
            best = (val, lam)
    val, lam = best
    q = (lam[0] * v1 + lam[1] * v2) / np.sqrt(val)
    qr, qd = q[:4], q[4:]
    qr_conj = qr * np.array([1.0, -1.0, -1.0, -1.0])
    trans = 2.0 * _qmul_wxyz(qd, qr_conj)[1:]
    rot = Rotation.from_quat(np.r_[qr[1:], qr[0]]).as_matrix()
    return make_transform(rot, trans)


_LINEAR = {"tsai": _tsai, "park": _park, "daniilidis": _daniilidis}


# ----------------------------------------------------------------------------------------------------------
# non-linear refinement and rejection


def _char_length(b: np.ndarray) -> float:
    """Median camera-to-pattern-origin distance, mm (at least 1 mm)."""
    return float(max(np.median(np.linalg.norm(b[:, :3, 3], axis=1)), 1.0))


def _noise_length(aij: np.ndarray, bij: np.ndarray, x: np.ndarray, fallback: float) -> float:
    """Translation-to-rotation residual scale ratio at x, mm/rad, clipped to [fallback / 20, 20 fallback]."""
    rv, t = _pair_errors(aij, bij, x)
    s_rot, s_trans = np.median(np.abs(rv)), np.median(np.abs(t))
    if not (s_rot > 1e-12 and s_trans > 1e-12):
        return fallback
    return float(np.clip(s_trans / s_rot, fallback / 20.0, fallback * 20.0))


def _combined(aij, bij, x, length) -> np.ndarray:
    rv, t = _pair_errors(aij, bij, x)
    return np.sqrt(np.sum(rv**2, axis=1) + np.sum(t**2, axis=1) / length**2)


class _PairCost:
    """Residuals `[log R_E, t_E / L]` of all pairs and their analytic Jacobian, X = (exp(p) R_0, t).

    With E = inv(A X) X B: R_E = R_X^T R_A^T R_X R_B and t_E = R_X^T (R_A^T (R_X t_B - t_A) + (R_A^T - I) t_X).
    A left perturbation R_X -> exp(w) R_X moves R_E by exp(R_X^T (R_A^T - I) w) (first order), and
    t_E by R_X^T ([v]x - R_A^T [R_X t_B]x) w with v = R_A^T (R_X t_B - t_A) + (R_A^T - I) t_X; w = J_l(p) dp.
    """

    def __init__(self, aij: np.ndarray, bij: np.ndarray, r0: np.ndarray, length: float):
        self.ra_t = np.swapaxes(aij[:, :3, :3], 1, 2)
        self.ta = aij[:, :3, 3]
        self.rb = bij[:, :3, :3]
        self.tb = bij[:, :3, 3]
        self.r0 = r0
        self.length = length
        self._cache: tuple | None = None

    def rotation(self, p: np.ndarray) -> np.ndarray:
        return Rotation.from_rotvec(p[:3]).as_matrix() @ self.r0

    def _eval(self, p: np.ndarray):
        if self._cache is not None and np.array_equal(self._cache[0], p):
            return self._cache[1]
        r_x, t_x = self.rotation(p), p[3:]
        rxtb = self.tb @ r_x.T  # R_X t_B
        v = np.einsum("pij,pj->pi", self.ra_t, rxtb - self.ta) + np.einsum("pij,j->pi", self.ra_t, t_x) - t_x
        r_e = r_x.T @ self.ra_t @ r_x @ self.rb
        out = (r_x, rxtb, v, _log_rotation(r_e), v @ r_x)  # v @ r_x == R_X^T v
        self._cache = (p.copy(), out)
        return out

    def fun(self, p: np.ndarray) -> np.ndarray:
        _, _, _, log_e, t_e = self._eval(p)
        return np.concatenate([log_e, t_e / self.length], axis=1).ravel()

    def jac(self, p: np.ndarray) -> np.ndarray:
        r_x, rxtb, v, log_e, _ = self._eval(p)
        jl = left_jacobian_so3(p[:3])
        ra_t_minus_i = self.ra_t - np.eye(3)
        d_rot = left_jacobian_inverse_so3(log_e) @ (r_x.T @ ra_t_minus_i)  # (P, 3, 3) per w
        d_tw = r_x.T @ (skew(v) - self.ra_t @ skew(rxtb))
        jac = np.zeros((len(v), 6, 6))
        jac[:, :3, :3] = d_rot @ jl
        jac[:, 3:, :3] = (d_tw @ jl) / self.length
        jac[:, 3:, 3:] = (r_x.T @ ra_t_minus_i) / self.length
        return jac.reshape(-1, 6)


def _refine(aij, bij, x0, length, loss) -> np.ndarray:
    """Robust least squares of all pair residuals, started at x0."""
    cost = _PairCost(aij, bij, x0[:3, :3], length)
    p0 = np.r_[np.zeros(3), x0[:3, 3]]
    f_scale = max(3.0 * 1.4826 * np.median(np.abs(cost.fun(p0))), 1e-9)
    fit = least_squares(
        cost.fun, p0, jac=cost.jac, loss=loss, f_scale=f_scale, method="trf", x_scale=np.r_[np.ones(3), [length] * 3]
    )
    return make_transform(cost.rotation(fit.x), fit.x[3:])


def _pose_scores(aij, bij, pairs, x, length, n, use) -> np.ndarray:
    """Median combined residual of each pose's pairs with the poses in `use`."""
    e = _combined(aij, bij, x, length)
    full = np.full((n, n), np.nan)
    full[pairs[:, 0], pairs[:, 1]] = e
    full[pairs[:, 1], pairs[:, 0]] = e
    full[:, ~use] = np.nan
    return np.nanmedian(full, axis=1)


def _solve_refined(m: _Motions, pairs: np.ndarray, n: int, length: float, loss: str, reject: bool):
    best = None
    for name, solver in _LINEAR.items():
        try:
            x = solver(m)
        except (np.linalg.LinAlgError, ValueError) as err:  # pragma: no cover - defensive
            logger.debug("refined: linear %s failed: %s", name, err)
            continue
        cost = float(np.median(_combined(m.aij, m.bij, x, length)))
        if np.isfinite(cost) and (best is None or cost < best[0]):
            best = (cost, x, name)
    if best is None:  # pragma: no cover - defensive
        raise CalibrationError("refined: every linear initialisation failed")
    length = _noise_length(m.aij, m.bij, best[1], fallback=length)
    logger.debug("refined: initialised from %s (median pair residual %.3g), L = %.1f mm", best[2], best[0], length)
    x = _refine(m.aij, m.bij, best[1], length, loss)
    mask = np.ones(n, dtype=bool)
    if reject and n >= 5:
        for _ in range(_REJECT_ROUNDS):
            s = _pose_scores(m.aij, m.bij, pairs, x, length, n, mask)
            med = np.median(s[mask])
            mad = 1.4826 * np.median(np.abs(s[mask] - med))
            new = s <= max(med + _REJECT_K * mad, 2.0 * med, 1e-6)
            if new.sum() < 3 or np.array_equal(new, mask):
                break
            keep = new[pairs[:, 0]] & new[pairs[:, 1]]
            sub = m.subset(keep)
            try:
                _check_motion(sub, what="inlier poses")
            except CalibrationError as err:
                logger.warning("refined: not rejecting poses %s: %s", np.flatnonzero(~new).tolist(), err)
                break
            mask = new
            x = _refine(sub.aij, sub.bij, x, length, loss)
        if not mask.all():
            logger.info("refined hand-eye: rejected poses %s", np.flatnonzero(~mask).tolist())
    return x, mask


# ----------------------------------------------------------------------------------------------------------
# public entry point


def _solve(a, b, method, loss, reject, check=True) -> tuple[np.ndarray, np.ndarray]:
    """Motion pairs, degeneracy check and one solve; returns (X, inlier mask)."""
    i, j = _pairs(len(a))
    m = _Motions.of(invert_transform(a[i]) @ a[j], b[i] @ invert_transform(b[j]))
    if check:
        _check_motion(m)
    if method == "refined":
        return _solve_refined(m, np.stack([i, j], axis=1), len(a), _char_length(b), loss, reject)
    return _LINEAR[method](m), np.ones(len(a), dtype=bool)


def calibrate_handeye(
    tracker_from_sensor,
    camera_from_pattern,
    method: str = "tsai",
    *,
    bootstrap: int = 0,
    seed: int = 0,
    loss: str = "soft_l1",
    reject_outliers: bool = True,
) -> HandEyeCalibration:
    """Solve AX = XB for the sensor-to-camera transform of a tracked camera (eye-in-hand).

    Args:
        tracker_from_sensor: (N, 4, 4) float64, A_i: tracked sensor/DRF poses in the tracker frame, mm.
        camera_from_pattern: (N, 4, 4) float64, B_i: pattern poses in the camera frame (extrinsics), mm,
            taken at the same instants as A_i.
        method: "tsai", "park", "daniilidis" or "refined" (see the module doc).
        bootstrap: number of bootstrap replicates for `rotation_std_deg` / `translation_std_mm` (0: none).
        seed: seed of the bootstrap resampling.
        loss: robust loss of "refined" (`scipy.optimize.least_squares` loss: "soft_l1", "huber", "linear", ...).
        reject_outliers: "refined" only: reject outlier poses and refit.

    Returns:
        HandEyeCalibration with X = `sensor_from_camera` such that
        `tracker_from_pattern = tracker_from_sensor[i] @ sensor_from_camera @ camera_from_pattern[i]`.

    Raises:
        ShapeError: inputs not (N, 4, 4) or of different lengths.
        CalibrationError: fewer than 3 poses; a NaN or non-rigid pose; pure translation (all relative
            rotations < 0.5 deg); all relative rotation axes parallel; unknown method or loss.
    """
    if method not in HANDEYE_METHODS:
        raise CalibrationError(f"method: expected one of {HANDEYE_METHODS}, got {method!r}")
    if loss not in _LOSSES:
        raise CalibrationError(f"loss: expected one of {_LOSSES}, got {loss!r}")
    if int(bootstrap) < 0:
        raise CalibrationError(f"bootstrap: expected >= 0 replicates, got {bootstrap}")
    a = _check_pose_stack(tracker_from_sensor, "tracker_from_sensor")
    b = _check_pose_stack(camera_from_pattern, "camera_from_pattern")
    if len(a) != len(b):
        raise ShapeError(f"camera_from_pattern: expected {len(a)} poses like tracker_from_sensor, got {len(b)}")
    n = len(a)
    if n < 3:
        raise CalibrationError(f"tracker_from_sensor: hand-eye calibration needs >= 3 poses, got {n}")

    x, mask = _solve(a, b, method, loss, reject_outliers)

    keep = np.flatnonzero(mask)
    i, j = _pairs(len(keep))
    i, j = keep[i], keep[j]
    rv, t = _pair_errors(invert_transform(a[i]) @ a[j], b[i] @ invert_transform(b[j]), x)
    rot_res = float(np.rad2deg(np.sqrt(np.mean(np.sum(rv**2, axis=1)))))
    trans_res = float(np.sqrt(np.mean(np.sum(t**2, axis=1))))
    tracker_from_pattern = average_transforms(a[mask] @ x @ b[mask])

    rot_std = trans_std = None
    n_boot = 0
    if bootstrap:
        rng = np.random.default_rng(seed)
        xs = []
        for _ in range(int(bootstrap)):
            idx = rng.choice(keep, size=len(keep), replace=True)
            if len(np.unique(idx)) < 3:
                continue
            try:
                xs.append(_solve(a[idx], b[idx], method, loss, reject=False)[0])
            except CalibrationError:
                continue
        n_boot = len(xs)
        if n_boot >= 2:
            xs = np.stack(xs)
            rots = Rotation.from_matrix(xs[:, :3, :3])
            dev = (rots.mean().inv() * rots).magnitude()
            rot_std = float(np.rad2deg(np.sqrt(np.mean(dev**2))))
            tr = xs[:, :3, 3]
            trans_std = float(np.sqrt(np.mean(np.sum((tr - tr.mean(0)) ** 2, axis=1))))
        else:
            logger.warning("hand-eye bootstrap: only %d of %d replicates succeeded", n_boot, bootstrap)

    return HandEyeCalibration(
        sensor_from_camera=x,
        rotation_residual_deg=rot_res,
        translation_residual_mm=trans_res,
        n_poses=n,
        method=method,
        rotation_std_deg=rot_std,
        translation_std_mm=trans_std,
        inlier_mask=mask,
        tracker_from_pattern=tracker_from_pattern,
        n_bootstrap=n_boot,
    )
