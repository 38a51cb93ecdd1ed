"""Registration and overlay error metrics: FRE, TRE, FLE, Fitzpatrick's predicted TRE, RPE in mm.

Thesis section 2.5:
- FRE, eq. 2.21: `FRE^2 = 1/N sum_i ||R x_i + t - y_i||^2` over the fiducials used for registration.
- Predicted TRE, eq. 2.22 (Fitzpatrick, West & Maurer 1998):
  `<TRE^2>(r) = <FLE^2>/N * (1 + 1/3 sum_k d_k^2 / f_k^2)`, with `d_k` the distance of target r from
  principal axis k of the fiducial configuration and `f_k` the RMS distance of the fiducials from it.
- TRE, eq. 2.23: the same RMS as eq. 2.21, over separate target points not used for registration.
- RPE, eq. 2.24: `RPE = err_p * d / f_p` (pixel error re-projected onto the plane at the target's depth).
And Fitzpatrick 1998's expected-value relation `<FRE^2> = (1 - 2/N) <FLE^2>` (3-D, rigid, isotropic FLE).

FLE here is always the RMS *3-D* localisation error, `sqrt(<FLE^2>)`: for isotropic Gaussian noise
with standard deviation sigma per axis it is `sqrt(3) * sigma`.

>>> round(float(reprojection_error_mm(10.0, 50.0, 500.0)), 6)
1.0
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from endoar.checks import check_shape
from endoar.errors import RegistrationError

logger = logging.getLogger(__name__)

__all__ = [
    "TRE_CLINICAL_BAR_MM",
    "RegistrationReport",
    "estimate_fle",
    "evaluate_registration",
    "expected_fre",
    "fre",
    "predicted_tre",
    "reprojection_error_mm",
    "rms",
    "tre",
    "tre_rms",
]

TRE_CLINICAL_BAR_MM = 2.0
"""The clinical safety bar: maximum TRE of 2 mm (thesis sections 2.1.3, 2.4, 2.5.1)."""


def _apply(fixed_from_moving, points_moving, name: str) -> np.ndarray:
    """Apply a (4, 4) rigid or similarity transform (no rigidity check: a scaled fit is allowed)."""
    t = check_shape(fixed_from_moving, "4 4", name="fixed_from_moving")
    p = check_shape(points_moving, "N 3", name=name)
    return p @ t[:3, :3].T + t[:3, 3]


def _pair(a, b, name_a: str, name_b: str) -> tuple[np.ndarray, np.ndarray]:
    pa = check_shape(a, "N 3", name=name_a)
    pb = check_shape(b, "M 3", name=name_b)
    if len(pa) != len(pb):
        raise RegistrationError(f"{name_a} has {len(pa)} points but {name_b} has {len(pb)}; they must correspond")
    return pa, pb


def rms(values) -> float:
    """Root mean square of distances, e.g. per-target TREs (mm in, mm out)."""
    v = np.asarray(values, dtype=np.float64).ravel()
    if v.size == 0:
        raise RegistrationError("rms: needs at least one value, got none")
    return float(np.sqrt(np.mean(v**2)))


def fre(fixed, moving, fixed_from_moving) -> float:
    """Fiducial registration error, thesis eq. 2.21.

    Args:
        fixed: (N, 3) fiducials in the fixed frame, mm.
        moving: (N, 3) corresponding fiducials in the moving frame, mm.
        fixed_from_moving: (4, 4) registration.

    Returns:
        RMS over fiducials of ||T x_i - y_i||, mm.
    """
    f, m = _pair(fixed, moving, "fixed", "moving")
    if len(f) == 0:
        raise RegistrationError("fre: needs at least one fiducial, got none")
    return rms(np.linalg.norm(_apply(fixed_from_moving, m, "moving") - f, axis=1))


def tre(targets_fixed, targets_moving, fixed_from_moving) -> np.ndarray:
    """Per-target registration error, the terms of thesis eq. 2.23.

    Args:
        targets_fixed: (M, 3) true target positions in the fixed frame, mm.
        targets_moving: (M, 3) the same targets in the moving frame (not used for registration), mm.
        fixed_from_moving: (4, 4) registration.

    Returns:
        (M,) distances ||T x_j - y_j||, mm. Their RMS (eq. 2.23) is `tre_rms` / `rms(tre(...))`.
    """
    tf, tm = _pair(targets_fixed, targets_moving, "targets_fixed", "targets_moving")
    return np.linalg.norm(_apply(fixed_from_moving, tm, "targets_moving") - tf, axis=1)


def tre_rms(targets_fixed, targets_moving, fixed_from_moving) -> float:
    """TRE as the RMS over targets, thesis eq. 2.23, mm."""
    return rms(tre(targets_fixed, targets_moving, fixed_from_moving))


def _check_n(n_fiducials) -> int:
    n = int(n_fiducials)
    if n != n_fiducials or n < 3:
        raise RegistrationError(f"n_fiducials: expected an integer >= 3, got {n_fiducials!r}")
    return n


def expected_fre(fle_rms_mm: float, n_fiducials: int) -> float:
    """RMS FRE expected for a given RMS FLE: `sqrt((1 - 2/N) <FLE^2>)` (Fitzpatrick 1998), mm."""
    n = _check_n(n_fiducials)
    fle_v = float(fle_rms_mm)
    if not np.isfinite(fle_v) or fle_v < 0:
        raise RegistrationError(f"fle_rms_mm: expected a finite value >= 0, got {fle_rms_mm!r}")
    return float(np.sqrt(1.0 - 2.0 / n) * fle_v)


def estimate_fle(fre_mm: float, n_fiducials: int) -> float:
    """RMS FLE implied by an (RMS) FRE through `<FRE^2> = (1 - 2/N) <FLE^2>` (Fitzpatrick 1998).

    The relation holds in expectation for independent, identically distributed, isotropic FLE
    and a rigid fit in 3-D; a single registration's FRE gives a noisy estimate (for Gaussian FLE,
    N FRE^2 / sigma^2 is chi-square with 3N - 6 degrees of freedom: FRE^2 scatters by
    sqrt(2 / (3N - 6)) relative).

    Args:
        fre_mm: RMS FRE of one registration (or sqrt of a mean FRE^2 over many), mm.
        n_fiducials: N >= 3 fiducials used in the registration.

    Returns:
        sqrt(<FLE^2>), mm (3-D RMS localisation error per fiducial).
    """
    n = _check_n(n_fiducials)
    f = float(fre_mm)
    if not np.isfinite(f) or f < 0:
        raise RegistrationError(f"fre_mm: expected a finite value >= 0, got {fre_mm!r}")
    return float(f / np.sqrt(1.0 - 2.0 / n))


def predicted_tre(fiducials_moving, targets_moving, fle_rms_mm: float) -> np.ndarray:
    """Fitzpatrick's predicted RMS TRE per target, thesis eq. 2.22.

    The principal axes are the eigenvectors (the *columns* of `eigh`'s result) of the scatter
    matrix of the fiducials after subtracting their centroid; both `d_k` and `f_k` are distances
    from lines through the centroid. (scikit-surgerycore 0.8.3's `compute_tre_from_fle` takes the
    eigenvector *rows* and passes each as a second *point* of the line, so its "axes" run from the
    centroid towards points near the origin: right only when the centroid is at the origin and the
    rows happen to be principal axes. 80 % off for a target of a configuration at (150, -80, -400) mm.)

    Args:
        fiducials_moving: (N, 3) fiducial configuration, mm (any frame: the result is invariant
            under a rigid motion applied to fiducials and targets together).
        targets_moving: (M, 3) or (3,) target points in the same frame, mm.
        fle_rms_mm: sqrt(<FLE^2>), the RMS 3-D fiducial localisation error, mm.

    Returns:
        (M,) sqrt(<TRE^2>) per target, mm ((1,) for a single (3,) target).

    Raises:
        RegistrationError: fewer than 3 fiducials, collinear fiducials, negative FLE.
    """
    fid = check_shape(fiducials_moving, "N 3", name="fiducials_moving")
    tgt = check_shape(np.atleast_2d(np.asarray(targets_moving, dtype=np.float64)), "M 3", name="targets_moving")
    n = len(fid)
    if n < 3:
        raise RegistrationError(f"fiducials_moving: need at least 3 fiducials, got {n}")
    fle_v = float(fle_rms_mm)
    if not np.isfinite(fle_v) or fle_v < 0:
        raise RegistrationError(f"fle_rms_mm: expected a finite value >= 0, got {fle_rms_mm!r}")
    centroid = fid.mean(axis=0)
    xc = fid - centroid
    _, axes = np.linalg.eigh(xc.T @ xc)  # axes[:, k] is principal axis k
    # Squared distance from the axis through the centroid: |x|^2 - (x . a_k)^2.
    proj_f = xc @ axes  # (N, 3)
    f2 = np.mean(np.sum(xc**2, axis=1)[:, None] - proj_f**2, axis=0)  # (3,)
    scale = np.sum(xc**2) / n
    if np.min(f2) <= 1e-12 * max(scale, 1e-300):
        raise RegistrationError(
            f"fiducials_moving: collinear or coincident configuration (RMS distances from principal axes "
            f"{np.sqrt(np.clip(f2, 0, None)).tolist()} mm); TRE is unbounded"
        )
    tc = tgt - centroid
    proj_t = tc @ axes
    d2 = np.clip(np.sum(tc**2, axis=1)[:, None] - proj_t**2, 0.0, None)  # (M, 3)
    tre2 = fle_v**2 / n * (1.0 + np.sum(d2 / f2, axis=1) / 3.0)
    return np.sqrt(tre2)


def reprojection_error_mm(error_px, depth_mm, focal_px) -> np.ndarray:
    """Re-projection error in mm, thesis eq. 2.24: `RPE = err_p * d / f_p` (vectorised, broadcasting).

    Args:
        error_px: (...) pixel distance between real and overlaid target, px (>= 0).
        depth_mm: (...) z-depth of the target in the camera frame, mm (> 0).
        focal_px: (...) focal length, px (> 0); for fx != fy pass the one along the error or their mean.

    Returns:
        (...) float64 error on the re-projected plane, mm. A 0-d array for scalar inputs.
    """
    e = np.asarray(error_px, dtype=np.float64)
    d = np.asarray(depth_mm, dtype=np.float64)
    f = np.asarray(focal_px, dtype=np.float64)
    for name, arr, ok in (
        ("error_px", e, lambda a: a >= 0),
        ("depth_mm", d, lambda a: a > 0),
        ("focal_px", f, lambda a: a > 0),
    ):
        if not np.all(np.isfinite(arr)) or not np.all(ok(arr)):
            want = ">= 0" if name == "error_px" else "> 0"
            raise RegistrationError(
                f"{name}: expected finite values {want}, got min {np.min(arr) if arr.size else 'n/a'}"
            )
    try:
        return e * d / f
    except ValueError as exc:
        raise RegistrationError(
            f"error_px {e.shape}, depth_mm {d.shape}, focal_px {f.shape}: shapes do not broadcast"
        ) from exc


@dataclasses.dataclass(frozen=True)
class RegistrationReport:
    """Error summary of one registration, built by `evaluate_registration`.

    Attributes:
        fre_mm: RMS FRE over the fiducials (eq. 2.21), mm.
        tre_mm: per-target TRE (eq. 2.23 terms), mm; empty when no targets were given.
        tre_rms_mm: RMS over `tre_mm`, mm; None when no targets were given.
        predicted_tre_mm: per-target predicted RMS TRE (eq. 2.22), mm; None without target positions.
        fle_mm: RMS FLE used for the prediction: the one given, else estimated from the FRE, mm.
        tre_over_2mm: True when the largest measured TRE (or, without measured TRE, the largest
            predicted TRE) exceeds `TRE_CLINICAL_BAR_MM`.
    """

    fre_mm: float
    tre_mm: list
    tre_rms_mm: float | None
    predicted_tre_mm: list | None
    fle_mm: float
    tre_over_2mm: bool

    def to_dict(self) -> dict:
        """JSON-ready plain lists and floats."""
        return {
            "fre_mm": float(self.fre_mm),
            "tre_mm": [float(v) for v in self.tre_mm],
            "tre_rms_mm": None if self.tre_rms_mm is None else float(self.tre_rms_mm),
            "predicted_tre_mm": None if self.predicted_tre_mm is None else [float(v) for v in self.predicted_tre_mm],
            "fle_mm": float(self.fle_mm),
            "tre_over_2mm": bool(self.tre_over_2mm),
        }


def evaluate_registration(
    fixed,
    moving,
    fixed_from_moving,
    targets_fixed=None,
    targets_moving=None,
    fle_mm: float | None = None,
) -> RegistrationReport:
    """FRE, measured TRE, predicted TRE and the 2 mm check for one registration.

    Args:
        fixed: (N, 3) fiducials in the fixed frame, mm.
        moving: (N, 3) fiducials in the moving frame, mm.
        fixed_from_moving: (4, 4) registration.
        targets_fixed: optional (M, 3) true target positions, fixed frame, mm.
        targets_moving: optional (M, 3) targets in the moving frame, mm; alone it gives the predicted
            TRE, with `targets_fixed` also the measured TRE.
        fle_mm: RMS FLE, mm; if None it is estimated from the FRE (`estimate_fle`).

    Returns:
        RegistrationReport. Logs a warning when the TRE exceeds the 2 mm bar.
    """
    f, m = _pair(fixed, moving, "fixed", "moving")
    if len(f) < 3:
        raise RegistrationError(f"fixed: need at least 3 fiducials, got {len(f)}")
    fre_mm = fre(f, m, fixed_from_moving)
    fle_v = estimate_fle(fre_mm, len(f)) if fle_mm is None else float(fle_mm)
    if targets_fixed is not None and targets_moving is None:
        raise RegistrationError("targets_fixed given without targets_moving; both are needed for a measured TRE")
    tre_list: list = []
    tre_rms_v = None
    pred = None
    if targets_moving is not None:
        pred = predicted_tre(m, targets_moving, fle_v).tolist()
        if targets_fixed is not None:
            per = tre(targets_fixed, targets_moving, fixed_from_moving)
            tre_list = per.tolist()
            tre_rms_v = rms(per)
    worst = max(tre_list) if tre_list else (max(pred) if pred else 0.0)
    over = bool(worst > TRE_CLINICAL_BAR_MM)
    if over:
        which = "measured" if tre_list else "predicted"
        logger.warning(
            "registration: %s TRE %.2f mm exceeds the %.1f mm clinical bar (FRE %.2f mm, FLE %.2f mm)",
            which,
            worst,
            TRE_CLINICAL_BAR_MM,
            fre_mm,
            fle_v,
        )
    return RegistrationReport(
        fre_mm=fre_mm,
        tre_mm=tre_list,
        tre_rms_mm=tre_rms_v,
        predicted_tre_mm=pred,
        fle_mm=fle_v,
        tre_over_2mm=over,
    )
