"""Point-based rigid (or similarity) registration of corresponding 3-D point sets.

Least squares in the sense of thesis eq. 2.21: find `R, t` (and optionally a scale `s`) minimising
`sum_i w_i ||s R x_i + t - y_i||^2` for moving points `x_i` and fixed points `y_i`.

Method: Arun, Huang & Blostein (1987) SVD of the cross-covariance, with Umeyama's (1991) sign
correction `D = diag(1, 1, det(V U^T))`, which returns a proper rotation (det +1) also for planar
configurations where Arun's plain `V U^T` returns a reflection. Scale is Umeyama's closed form.

>>> import numpy as np
>>> moving = np.array([[0., 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]])
>>> fixed = moving + [1., 2, 3]
>>> reg = register_points(fixed, moving)
>>> np.allclose(reg.fixed_from_moving[:3, 3], [1, 2, 3]), round(reg.fre_mm, 9)
(True, 0.0)
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from endoar.checks import check_shape
from endoar.errors import RegistrationError

logger = logging.getLogger(__name__)

__all__ = ["PointRegistration", "register_points"]

# Relative size of the second singular value of the centred points below which the configuration
# is treated as collinear (rank < 2): the rotation about the line is then undetermined.
_RANK_TOL = 1e-9


@dataclasses.dataclass(frozen=True)
class PointRegistration:
    """Result of `register_points`.

    Attributes:
        fixed_from_moving: (4, 4) float64 transform mapping moving points into the fixed frame, mm.
            With `allow_scale` its 3x3 block is `scale * R`; otherwise it is rigid.
        scale: the isotropic scale in the 3x3 block (1.0 unless `allow_scale`).
        fre_mm: fiducial registration error (thesis eq. 2.21), the weighted RMS of the residuals
            (the plain RMS when unweighted), mm.
        residuals_mm: (N,) distance ||T x_i - y_i|| for every input point, zero-weighted ones too, mm.
        n_points: number of points that took part (positive weight).
    """

    fixed_from_moving: np.ndarray
    scale: float
    fre_mm: float
    residuals_mm: np.ndarray
    n_points: int

    def to_dict(self) -> dict:
        """JSON-ready plain lists and floats."""
        return {
            "fixed_from_moving": self.fixed_from_moving.tolist(),
            "scale": float(self.scale),
            "fre_mm": float(self.fre_mm),
            "residuals_mm": self.residuals_mm.tolist(),
            "n_points": int(self.n_points),
        }


#: largest coordinate accepted, mm (100 m: beyond any tracker or scanner; larger values are not mm points)
MAX_COORDINATE_MM = 1e5


def _check_pair(fixed, moving) -> tuple[np.ndarray, np.ndarray]:
    f = check_shape(fixed, "N 3", name="fixed", finite=False)
    m = check_shape(moving, "M 3", name="moving", finite=False)
    if len(f) != len(m):
        raise RegistrationError(
            f"fixed and moving must hold corresponding points: got {len(f)} fixed and {len(m)} moving"
        )
    for name, arr in (("fixed", f), ("moving", m)):
        if not np.all(np.isfinite(arr)):
            bad = np.unique(np.nonzero(~np.isfinite(arr))[0])
            raise RegistrationError(f"{name}: contains NaN or inf at rows {bad[:10].tolist()}")
        far = np.flatnonzero(np.abs(arr).max(axis=1) > MAX_COORDINATE_MM)
        if far.size:
            raise RegistrationError(f"{name}: rows {far[:10].tolist()} lie beyond {MAX_COORDINATE_MM:g} mm "
                                    "(not points in mm?)")
    return f, m


def _check_weights(weights, n: int) -> np.ndarray:
    if weights is None:
        return np.ones(n)
    w = check_shape(weights, "N", name="weights", finite=False)
    if len(w) != n:
        raise RegistrationError(f"weights: expected {n} weights (one per point), got {len(w)}")
    if not np.all(np.isfinite(w)) or np.any(w < 0):
        raise RegistrationError(f"weights: must be finite and >= 0, got min {np.nanmin(w) if w.size else 'n/a'}")
    return w


def _check_spread(centred: dict[str, np.ndarray], w: np.ndarray) -> None:
    """Raise unless each set of weighted centred points spans at least a plane (rank >= 2)."""
    # SVD of the weighted points themselves: singular values of a rank-1 set come out at ~eps * s0, whereas
    # square roots of the scatter matrix's eigenvalues carry ~sqrt(eps) * s0 of round-off
    sw = np.sqrt(w)[:, None]
    for name, c in centred.items():
        s = np.linalg.svd(sw * c, compute_uv=False)  # descending
        if s[0] <= 1e-12 or s[1] <= _RANK_TOL * s[0]:
            kind = "coincident" if s[0] <= 1e-12 else "collinear"
            raise RegistrationError(
                f"{name}: points are {kind} (singular values of the centred points {np.round(s, 12).tolist()}); "
                "need at least 3 non-collinear points"
            )


def register_points(fixed, moving, weights=None, allow_scale: bool = False) -> PointRegistration:
    """Rigid (or similarity) transform that best maps `moving` onto `fixed` in least squares.

    Args:
        fixed: (N, 3) float64, mm, fixed frame (e.g. fiducials measured by the tracker).
        moving: (N, 3) float64, mm, moving frame (e.g. the same fiducials in the CT model);
            row i corresponds to row i of `fixed`.
        weights: optional (N,) non-negative weights; a zero weight removes a point.
        allow_scale: also estimate an isotropic scale (Umeyama); the returned matrix then
            carries `scale * R` in its 3x3 block.

    Returns:
        PointRegistration with `fixed_from_moving` such that `fixed ~= transform_points(T, moving)`.

    Raises:
        ShapeError: arrays not shaped (N, 3).
        RegistrationError: mismatched lengths, NaN/inf, bad weights, fewer than 3 weighted points,
            or coincident / collinear points (centred rank < 2).
    """
    f, m = _check_pair(fixed, moving)
    w = _check_weights(weights, len(f))
    used = w > 0
    n_used = int(used.sum())
    if n_used < 3:
        raise RegistrationError(f"register_points: need at least 3 points with positive weight, got {n_used}")
    wn = w / w.sum()
    f_mean = wn @ f
    m_mean = wn @ m
    fc = f - f_mean
    mc = m - m_mean
    _check_spread({"moving": mc[used], "fixed": fc[used]}, wn[used])

    # Cross-covariance H = sum w_i (x_i - x_mean)(y_i - y_mean)^T  (Arun eq. 11, weighted).
    h = (wn[:, None] * mc).T @ fc
    u, s, vt = np.linalg.svd(h)
    d = np.ones(3)
    d[2] = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    rot = vt.T @ np.diag(d) @ u.T
    if allow_scale:
        var_m = float(wn @ np.einsum("ij,ij->i", mc, mc))
        scale = float((s * d).sum() / var_m)
        if scale <= 0:
            raise RegistrationError(f"register_points: estimated scale is not positive ({scale:.3g})")
    else:
        scale = 1.0
    trans = f_mean - scale * rot @ m_mean
    out = np.eye(4)
    out[:3, :3] = scale * rot
    out[:3, 3] = trans
    res = np.linalg.norm(m @ out[:3, :3].T + trans - f, axis=1)
    fre_mm = float(np.sqrt(wn @ res**2))
    logger.debug("register_points: N=%d, scale=%.6g, FRE=%.4g mm", n_used, scale, fre_mm)
    return PointRegistration(fixed_from_moving=out, scale=scale, fre_mm=fre_mm, residuals_mm=res, n_points=n_used)
