"""A physics prior for the FBG pose model: wavelength shifts -> constant-curvature arc -> tip pose, and an ELM on
the residual (thesis section 3.2.2 learns the whole map; this keeps the part physics knows out of the learner).

Why: an RBF ELM trained online on the poses the camera saw extrapolates badly where the robot goes next while the
camera is blind (darkness: the spiral's bend keeps growing, and 40 s of it are new ground). The body bends on a
constant-curvature arc, and a grating on the helix reads, to first order, a strain linear in the curvature vector
(kappa R cos(theta_i - phi) through the Poisson term, robot/fiber.py) and in the chamber ballooning (linear in the
commanded pressures); the strain transfer compresses less than it stretches (a kink at zero shift). So

    arc = (L0 kappa_x, L0 kappa_y, L) = W^T f,   f = [1, (x - m) / s, max(x, 0) / s, (p - m_p) / s_p]

(x the shifts in pm, p the commanded pressures in kPa; m, s from the initial block) is linear in W, fitted by ridge
least squares and updated online by recursive least squares, and it extrapolates as the arc does, linearly in
curvature, where the tip pose (the constant-curvature map, exact for the twin's body and the thesis's model) does
not. The labels: each VO tip pose's position, inverted in closed form to the arc through it (an arc from the base
origin, tangent to +z: phi = atan2(y, x), theta = 2 atan2(r, z), kappa = 2 r / (r^2 + z^2), L = theta / kappa).
Only the label's position is inverted (the VO's position is its best part; the twist about the backbone does not
move the camera, which sits on the axis). Nothing in here knows the twin's truth or its perturbed parameters: the
inputs are the interrogator's shifts, the commanded pressures and the VO labels in the anchored base frame.

The residual (what the arc model misses: the anchor's small similarity error, the twist, the camera label's frame)
is learned by an `OnlineELM` on the shifts, as base-frame position difference and rotation R_label R_prior^T.

`PhysicsELM` has the `OnlineELM` interface (fit / update / predict / fitted) with the pressures as a second input.
"""

from __future__ import annotations

import logging

import numpy as np
import scipy.linalg

from endoar.checks import check_shape
from endoar.errors import ShapeError
from endoar.fusion.elm import ELMError, OnlineELM, PosePrediction
from endoar.geometry.transforms import check_transform, make_transform

logger = logging.getLogger(__name__)

__all__ = ["arc_from_tip_position", "base_from_tip_of_arc", "ArcPrior", "PhysicsELM"]

_MIN_STD = 1e-3


def arc_from_tip_position(position_mm) -> np.ndarray:
    """The constant-curvature arc from the base origin (tangent +z) whose end is at a tip position.

    Args:
        position_mm: (..., 3) tip positions, mm, robot base frame (z > 0: along the unbent axis).

    Returns:
        (..., 3) float64: kappa_x, kappa_y (1/mm; kappa (cos phi, sin phi)), arc length L (mm). Singular-free at
        zero curvature (a straight body gives (0, 0, z)).

    Raises:
        ShapeError: wrong shape, NaN / inf, or z <= 0 (no arc of less than 180 deg reaches it).
    """
    p = check_shape(position_mm, "... 3", name="position_mm")
    if np.any(p[..., 2] <= 0):
        raise ShapeError(f"position_mm: expected z > 0 (in front of the base), "
                         f"got min z {float(p[..., 2].min()):.3g} mm")
    r = np.hypot(p[..., 0], p[..., 1])
    z = p[..., 2]
    d2 = r * r + z * z
    # kappa (cos phi, sin phi) = 2 (x, y) / (r^2 + z^2); L = theta / kappa with theta = 2 atan2(r, z)
    kxy = 2.0 * p[..., :2] / d2[..., None]
    ratio = np.where(r > 1e-9, 2.0 * np.arctan2(r, z) / np.maximum(r, 1e-300), 2.0 / z)  # theta / r
    length = ratio * d2 / 2.0
    return np.concatenate([kxy, length[..., None]], axis=-1)


def base_from_tip_of_arc(arc) -> np.ndarray:
    """Twist-free constant-curvature tip poses of arcs (the map of robot/continuum.py, batched).

    Args:
        arc: (..., 3) kappa_x, kappa_y (1/mm), L (mm).

    Returns:
        (..., 4, 4) base_from_tip, mm.
    """
    a = check_shape(arc, "... 3", name="arc")
    kappa = np.hypot(a[..., 0], a[..., 1])
    phi = np.arctan2(a[..., 1], a[..., 0])
    length = a[..., 2]
    theta = kappa * length
    lateral = length * (theta / 2) * np.sinc(theta / 2 / np.pi) ** 2
    axial = length * np.sinc(theta / np.pi)
    c, s = np.cos(phi), np.sin(phi)
    ct, st = np.cos(theta), np.sin(theta)
    out = np.zeros(a.shape[:-1] + (4, 4))
    # R = Rz(phi) Ry(theta) Rz(-phi)
    out[..., 0, 0] = c * c * ct + s * s
    out[..., 0, 1] = c * s * (ct - 1.0)
    out[..., 0, 2] = c * st
    out[..., 1, 0] = c * s * (ct - 1.0)
    out[..., 1, 1] = s * s * ct + c * c
    out[..., 1, 2] = s * st
    out[..., 2, 0] = -c * st
    out[..., 2, 1] = -s * st
    out[..., 2, 2] = ct
    out[..., 0, 3] = c * lateral
    out[..., 1, 3] = s * lateral
    out[..., 2, 3] = axial
    out[..., 3, 3] = 1.0
    return out


class ArcPrior:
    """Linear map (ridge fit, then recursive least squares) from FBG shifts and pressures to the arc.

    Args:
        n_inputs: gratings.
        n_pressures: chambers (0: no pressure input).
        ridge: Tikhonov term of the initial fit (features are O(1)).
        reference_length_mm: L0, scales the curvature outputs to O(1) (L0 kappa).
        kink: add max(x, 0) features (the strain transfer compresses less than it stretches).
    """

    def __init__(self, n_inputs: int = 17, n_pressures: int = 3, *, ridge: float = 1e-3,
                 reference_length_mm: float = 90.0, kink: bool = True):
        if n_inputs < 1 or n_pressures < 0:
            raise ELMError(f"n_inputs >= 1 and n_pressures >= 0 expected, got {n_inputs}, {n_pressures}")
        if not ridge > 0 or not reference_length_mm > 0:
            raise ELMError(f"ridge and reference_length_mm: expected > 0, got {ridge}, {reference_length_mm}")
        self.n_inputs, self.n_pressures = int(n_inputs), int(n_pressures)
        self.ridge, self.reference_length_mm, self.kink = float(ridge), float(reference_length_mm), bool(kink)
        self._w = self._p = None
        self.n_updates = 0

    @property
    def fitted(self) -> bool:
        return self._w is not None

    @property
    def n_features(self) -> int:
        return 1 + self.n_inputs * (2 if self.kink else 1) + self.n_pressures

    def _check(self, shifts_pm, pressures_kpa) -> tuple[np.ndarray, np.ndarray]:
        x = check_shape(np.atleast_2d(shifts_pm), f"M {self.n_inputs}", name="shifts_pm")
        p = check_shape(np.atleast_2d(pressures_kpa), f"{len(x)} {self.n_pressures}", name="pressures_kpa")
        return x, p

    def features(self, shifts_pm, pressures_kpa) -> np.ndarray:
        """(M, n_features) f = [1, (x - m) / s, max(x, 0) / s, (p - m_p) / s_p] of (M, n) shifts, (M, c) pressures."""
        if not self.fitted:
            raise ELMError("ArcPrior.features: not fitted; call fit first")
        x, p = self._check(shifts_pm, pressures_kpa)
        cols = [np.ones((len(x), 1)), (x - self._x_mean) / self._x_std]
        if self.kink:
            cols.append(np.maximum(x, 0.0) / self._x_std)
        if self.n_pressures:
            cols.append((p - self._p_mean) / self._p_std)
        return np.concatenate(cols, axis=1)

    def _targets(self, base_from_tip: np.ndarray) -> np.ndarray:
        arc = arc_from_tip_position(base_from_tip[:, :3, 3])
        return np.concatenate([arc[:, :2] * self.reference_length_mm, arc[:, 2:]], axis=1)

    def fit(self, shifts_pm, pressures_kpa, base_from_tip) -> "ArcPrior":
        """Ridge fit on (M, n) shifts, (M, c) pressures and (M, 4, 4) tip poses in the base frame (mm)."""
        x, p = self._check(shifts_pm, pressures_kpa)
        poses = check_transform(base_from_tip, name="base_from_tip")
        if poses.shape != (len(x), 4, 4) or len(x) < 10:
            raise ShapeError(f"base_from_tip: expected ({len(x)}, 4, 4) with at least 10 rows, got {poses.shape}")
        self._x_mean = x.mean(axis=0)
        self._x_std = np.maximum(x.std(axis=0), _MIN_STD)
        self._p_mean = p.mean(axis=0)
        self._p_std = np.maximum(p.std(axis=0), _MIN_STD)
        self._w = np.zeros((self.n_features, 3))  # so that features() works
        f = self.features(x, p)
        gram = f.T @ f
        gram[np.diag_indices_from(gram)] += self.ridge
        chol = scipy.linalg.cho_factor(gram, lower=True)
        self._w = scipy.linalg.cho_solve(chol, f.T @ self._targets(poses))
        self._p = scipy.linalg.cho_solve(chol, np.eye(len(gram)))
        self.n_updates = 0
        return self

    def update(self, shifts_pm, pressures_kpa, base_from_tip) -> None:
        """One recursive-least-squares step on one sample ((n,), (c,), (4, 4))."""
        if not self.fitted:
            raise ELMError("ArcPrior.update: not fitted; call fit first")
        f = self.features(shifts_pm, pressures_kpa)[0]
        y = self._targets(check_transform(base_from_tip, name="base_from_tip")[None])[0]
        pf = self._p @ f
        denom = 1.0 + f @ pf
        self._w += np.outer(pf / denom, y - f @ self._w)
        self._p -= np.outer(pf, pf) / denom
        self.n_updates += 1

    def arc(self, shifts_pm, pressures_kpa) -> np.ndarray:
        """(M, 3) kappa_x, kappa_y (1/mm), L (mm)."""
        out = self.features(shifts_pm, pressures_kpa) @ self._w
        return np.concatenate([out[:, :2] / self.reference_length_mm, out[:, 2:]], axis=1)

    def predict(self, shifts_pm, pressures_kpa) -> np.ndarray:
        """(M, 4, 4) base_from_tip of the predicted arcs, mm."""
        return base_from_tip_of_arc(self.arc(shifts_pm, pressures_kpa))


def _residual(label: np.ndarray, prior: np.ndarray) -> np.ndarray:
    """(M, 4, 4) base-frame residual: rotation R_label R_prior^T, translation p_label - p_prior."""
    return make_transform(label[:, :3, :3] @ np.swapaxes(prior[:, :3, :3], 1, 2), label[:, :3, 3] - prior[:, :3, 3])


class PhysicsELM:
    """The arc prior times an ELM residual: base_from_tip = residual (+) prior (see the module docstring).

    Args:
        n_inputs: gratings; n_pressures: chambers.
        n_nodes, seed, **elm_kwargs: the residual `OnlineELM`.
        ridge: the arc prior's ridge.

    `fit(shifts, pressures, target_from_tip)`, `update(...)` (one sample) and `predict(shifts, pressures)` as
    `OnlineELM`'s, with (M, c) / (c,) commanded pressures, kPa, as the second argument; poses in the robot base
    frame, mm (the arc inversion needs the base frame: z along the unbent axis).
    """

    def __init__(self, n_inputs: int = 17, n_pressures: int = 3, n_nodes: int = 200, *, seed: int = 0,
                 ridge: float = 1e-3, **elm_kwargs):
        self.prior = ArcPrior(n_inputs, n_pressures, ridge=ridge)
        self.residual = OnlineELM(n_inputs, n_nodes, seed=seed, **elm_kwargs)

    @property
    def fitted(self) -> bool:
        return self.prior.fitted and self.residual.fitted

    @property
    def n_updates(self) -> int:
        return self.residual.n_updates

    def fit(self, shifts_pm, pressures_kpa, target_from_tip) -> "PhysicsELM":
        poses = check_transform(target_from_tip, name="target_from_tip")
        self.prior.fit(shifts_pm, pressures_kpa, poses)
        prior = self.prior.predict(shifts_pm, pressures_kpa)
        self.residual.fit(shifts_pm, _residual(poses, prior))
        return self

    def update(self, shifts_pm, pressures_kpa, target_from_tip) -> None:
        """One sample: the residual against the prior before the prior learns it, then both learn."""
        pose = check_transform(target_from_tip, name="target_from_tip")
        prior = self.prior.predict(shifts_pm, pressures_kpa)
        self.residual.update(shifts_pm, _residual(pose[None], prior)[0])
        self.prior.update(shifts_pm, pressures_kpa, pose)

    def predict(self, shifts_pm, pressures_kpa) -> PosePrediction:
        """Poses with the residual ELM's predictive 1-sigma (N = 1 for one sample, else M)."""
        prior = self.prior.predict(shifts_pm, pressures_kpa)
        res = self.residual.predict(np.atleast_2d(shifts_pm))
        d = res.transforms()
        rot = d[:, :3, :3] @ prior[:, :3, :3]
        pos = prior[:, :3, 3] + d[:, :3, 3]
        from scipy.spatial.transform import Rotation

        return PosePrediction(position_mm=pos, quat_xyzw=Rotation.from_matrix(rot).as_quat(),
                              position_std_mm=res.position_std_mm, orientation_std_deg=res.orientation_std_deg)
