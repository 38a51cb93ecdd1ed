"""Extreme learning machine with RBF nodes: FBG wavelength shifts -> soft-robot tip pose, learnt online.

Thesis section 3.2.2, eqs. 3.1-3.17: a single-hidden-layer network whose hidden layer is fixed (RBF centres and
widths) and whose output weights `beta` are a linear least-squares solution (ELM, eqs. 3.2-3.7), first fitted on
an initial block of samples, then updated sample by sample (OS-ELM, eqs. 3.9-3.11, recursive least squares) with
a forgetting factor w (FOS-ELM, eqs. 3.12-3.17), so that the map follows slow changes (temperature, creep) while
visual SLAM supplies the targets.

Corrections to the thesis's equations (and one deliberate change, the ridge), as implemented here:

- eq. 3.3 lacks the minus sign: an RBF node is `phi_i(x) = exp(-||x - a_i||^2 / b_i)`.
- eq. 3.4 rewrites `a_i` and `lambda(j)` "as an inner product a_i lambda(j) + b_i": that is the sigmoid/additive
  node; an RBF node depends on the *distance* ||lambda(j) - a_i||, so Phi[j, i] = phi_i(lambda(j)) as in eq. 3.3.
- eq. 3.7 (Moore-Penrose) and eq. 3.9 ((Phi^T Phi)^-1) are replaced by ridge least squares,
  beta = (Phi^T Phi + ridge I)^-1 Phi^T Z, solved by Cholesky (never an explicit inverse for beta): RBF Gram
  matrices of smooth data are numerically rank deficient, and fewer samples than nodes are then allowed.
- eq. 3.17 is written for M^(k) but is the Sherman-Morrison recursion of H^(k) = K^(k)^-1 (eq. 3.15, the inverse
  weighted Gram matrix, "covariance" P), with N^(k) = H^(k-1) Phi^(k)^T a column (Phi^(k) is a row):

      P_k = (P_{k-1} - P_{k-1} h h^T P_{k-1} / (w + h^T P_{k-1} h)) / w
      beta_k = beta_{k-1} + P_k h (z - h^T beta_{k-1})^T,   with P_k h = P_{k-1} h / (w + h^T P_{k-1} h).

  It is the recursion of K_k = w K_{k-1} + h h^T, i.e. of the weighted least squares in which a sample of age a
  (updates since it arrived) has weight w^a; the initial block, ridge term included, has weight w^k after k
  updates (so the ridge decays too: K_k = w^k (Phi0^T Phi0 + ridge I) + sum_j w^(k-j) h_j h_j^T).

Design (each choice measured on `synthetic_fbg_dataset` with 450 initial samples; bench/bench_elm.py reruns it):

- Inputs are normalised per grating with the mean/std of the initial block (std below 1e-3 pm -> 1).
- Hidden features: n_nodes Gaussian RBFs, centres by k-means++ seeding on the normalised initial samples (seeded;
  when there are fewer samples than nodes, the pool is padded with jittered copies), widths
  b_i = (width_scale * mean distance from centre i to its `n_neighbours` nearest other centres)^2; then a constant
  column and the normalised inputs themselves (a linear part, `linear_terms=True`). The linear part carries the
  dominant, nearly linear strain-curvature relation (held-out error 0.11 mm with it, 0.22 mm without) and makes the
  prediction, and its variance, extrapolate smoothly outside the RBF support instead of collapsing to the mean.
  Random subsets, farthest-point sampling and Lloyd-refined k-means centres were within 15 % of k-means++.
- Outputs: position minus the initial mean (3) and the rotation vector of R_mean^T R (3), R_mean the chordal mean
  rotation of the initial block (`orientation="rotvec"`); or the first two columns of R (Zhou et al. 2019, 6-D,
  re-orthonormalised by Gram-Schmidt, `orientation="6d"`): same position, orientation 0.12 deg (rotvec) vs
  0.17 deg (6-D). The quaternion output is unit and in the hemisphere of the mean rotation's quaternion (taken
  with w >= 0), so it is sign-continuous.
- Wind-up (forgetting without excitation makes the unexcited eigenvalues of P grow as w^-k): trace-bounded
  forgetting. Before each rank-1 update the factor actually used is raised from w towards 1 just enough that
  trace(P_k) <= windup_factor * trace(P_fit) (a closed-form root of a quadratic; O(1) extra work, "constant-trace"
  RLS once the bound is reached); while the bound is not reached the recursion is exactly exponential forgetting.
  Every `check_every` updates (and after `fit`) the eigenvalues of P are checked: P is re-symmetrised and its
  eigenvalues are clamped into [lambda_max / max_condition, lambda_max], which also restores positive
  definiteness lost to rounding. The rank-1 step subtracts outer(u, u) with u = P h / sqrt(w + q), which keeps P
  exactly (bitwise) symmetric; the chunk (Woodbury) step symmetrises explicitly. Directional forgetting would avoid
  wind-up without a bound but is not the w^age weighting of eqs. 3.15-3.16, which this keeps exactly until the
  bound is reached.
- Cost: a single update is O(F^2) numpy/BLAS work, F = n_features (218): ~0.28 ms including input validation.
  Small BLAS-3 calls (chunk update, fit) suffer badly from thread oversubscription on small machines: run the
  process with OPENBLAS_NUM_THREADS=1 (a chunk of 20 takes 0.65 ms single-threaded, 16 ms with two contended
  threads on a loaded 2-core box).
- Uncertainty: per output j a residual variance s_j^2, initialised from the leave-one-out residuals of the ridge
  fit and then exponentially weighted (memory `noise_memory` samples) from the a-priori residuals of the updates,
  each normalised by its own predictive factor; the predictive variance is s_j^2 (1 + phi^T P phi), which grows
  away from the training data. `position_std_mm` is the 3-D value sqrt(sum_xyz var) (the RMS of the Euclidean
  position error); `orientation_std_deg` is the RMS rotation angle (rotvec: sqrt of the summed variances; 6-D:
  sqrt(0.75 * summed column variances), the isotropic small-angle relation).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.linalg
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist
from scipy.spatial.transform import Rotation

from endoar.checks import check_shape
from endoar.errors import EndoarError, ShapeError
from endoar.geometry.transforms import check_transform, make_transform

logger = logging.getLogger(__name__)

__all__ = ["ELMError", "PosePrediction", "OnlineELM", "synthetic_fbg_dataset"]

_MIN_STD_PM = 1e-3  # below any interrogator's resolution (~1 pm): a grating that never moved
_MIN_FIT_SAMPLES = 10
_STATE_VERSION = 1


class ELMError(EndoarError, ValueError):
    """The ELM cannot do what was asked: not fitted, too few samples, bad parameter, bad saved state."""


@dataclass(frozen=True)
class PosePrediction:
    """Tip poses predicted from FBG shifts, with a per-sample predictive 1-sigma.

    Attributes:
        position_mm: (N, 3) float64, mm, target frame (the frame of the training poses, e.g. robot base).
        quat_xyzw: (N, 4) unit quaternions, scalar last, in the hemisphere of the training mean rotation.
        position_std_mm: (N,) 3-D position 1-sigma, sqrt(var_x + var_y + var_z) (RMS Euclidean error), mm.
        orientation_std_deg: (N,) RMS rotation-angle 1-sigma, degrees.
    """

    position_mm: np.ndarray
    quat_xyzw: np.ndarray
    position_std_mm: np.ndarray
    orientation_std_deg: np.ndarray

    def transforms(self) -> np.ndarray:
        """(N, 4, 4) target_from_tip transforms, mm."""
        return make_transform(Rotation.from_quat(self.quat_xyzw).as_matrix(), self.position_mm)

    def to_dict(self) -> dict:
        return {
            "position_mm": self.position_mm.tolist(),
            "quat_xyzw": self.quat_xyzw.tolist(),
            "position_std_mm": self.position_std_mm.tolist(),
            "orientation_std_deg": self.orientation_std_deg.tolist(),
        }


def _kmeanspp(points: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """k-means++ seeding (Arthur & Vassilvitskii 2007): D^2-weighted sampling of k distinct rows."""
    n = len(points)
    chosen = np.empty(k, dtype=np.int64)
    chosen[0] = rng.integers(n)
    d2 = np.sum((points - points[chosen[0]]) ** 2, axis=1)
    for i in range(1, k):
        total = d2.sum()
        if total <= 0.0:  # every remaining point coincides with a centre
            free = np.setdiff1d(np.arange(n), chosen[:i])
            chosen[i] = rng.choice(free)
        else:
            chosen[i] = rng.choice(n, p=d2 / total)
        d2 = np.minimum(d2, np.sum((points - points[chosen[i]]) ** 2, axis=1))
    return points[chosen].copy()


def _rotvec_from_matrix(rot: np.ndarray) -> np.ndarray:
    """(M, 3, 3) rotations -> (M, 3) rotation vectors, rad; numpy log map, scipy for angles within 1e-3 of pi."""
    flat = rot.reshape(-1, 9)
    skew = 0.5 * (flat[:, [7, 2, 3]] - flat[:, [5, 6, 1]])  # vee((R - R^T) / 2) = sin(angle) axis
    sin = np.sqrt(np.einsum("ij,ij->i", skew, skew))
    cos = 0.5 * (flat[:, 0] + flat[:, 4] + flat[:, 8] - 1.0)
    angle = np.arctan2(sin, cos)
    factor = np.where(sin > 1e-12, angle / np.maximum(sin, 1e-300), 1.0)  # angle / sin(angle) -> 1 at 0
    out = skew * factor[:, None]
    near_pi = angle > np.pi - 1e-3  # the skew part vanishes there: let scipy take the symmetric part
    if np.any(near_pi):
        out[near_pi] = Rotation.from_matrix(rot[near_pi]).as_rotvec()
    return out


def _quat_xyzw_from_rotvec(rotvec: np.ndarray) -> np.ndarray:
    """(M, 3) rotation vectors -> (M, 4) unit quaternions (x, y, z, w), w = cos(angle / 2)."""
    angle = np.sqrt(np.einsum("ij,ij->i", rotvec, rotvec))
    safe = np.where(angle > 1e-6, angle, 1.0)
    half_sinc = np.where(angle > 1e-6, np.sin(0.5 * safe) / safe, 0.5 - angle**2 / 48.0)  # sin(a/2)/a
    return np.concatenate([rotvec * half_sinc[:, None], np.cos(0.5 * angle)[:, None]], axis=1)


def _quat_left_matrix(q: np.ndarray) -> np.ndarray:
    """(4, 4) L(q) with q * p = L(q) p for xyzw quaternions (Hamilton product; R_q R_p as matrices)."""
    x, y, z, w = q
    return np.array([[w, -z, y, x], [z, w, -x, y], [-y, x, w, z], [-x, -y, -z, w]])


def _gram_schmidt(six: np.ndarray) -> np.ndarray:
    """(M, 6) first two columns of R (c1, c2) -> (M, 3, 3) rotation matrices (Zhou et al. 2019)."""
    a, b = six[:, :3], six[:, 3:]
    c1 = a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-12)
    b = b - np.sum(c1 * b, axis=1, keepdims=True) * c1
    c2 = b / np.maximum(np.linalg.norm(b, axis=1, keepdims=True), 1e-12)
    return np.stack([c1, c2, np.cross(c1, c2)], axis=-1)


class OnlineELM:
    """RBF extreme learning machine with ridge initial fit and online (forgetting) RLS updates.

    Args:
        n_inputs: number of gratings (input dimension).
        n_nodes: number of RBF hidden nodes (thesis: 200).
        forgetting: w in (0, 1]; 1 = OS-ELM (all samples weigh the same), < 1 = FOS-ELM, memory ~ 1 / (1 - w).
        ridge: Tikhonov term added to Phi^T Phi at the initial fit. 1e-4: on the synthetic robot map (450 samples)
            the held-out error is 0.111 mm at 1e-4, 0.098 mm at 1e-5..1e-6 and 0.152 / 0.277 mm at 1e-3 / 1e-2,
            while cond(P) is 7e7 at 1e-4 and 7e8..7e9 below it; 1e-4 keeps P two decades under `max_condition`
            (room for the wind-up bound and for RLS rounding) for ~12 % of fit error, which the online updates
            then reduce (0.08 mm after 2000 updates). The features are O(1) (RBFs in [0, 1], normalised inputs).
        width_scale: multiplies the RBF widths derived from centre spacing. 3: held-out error 1.29 / 0.22 / 0.11 /
            0.13 / 0.20 mm at 1 / 2 / 3 / 4 / 6 (the data lie on a 3-D manifold in the 17-D input space, so the
            17-D spacing of the centres underestimates the useful width).
        seed: seeds the centre selection.
        max_condition: bound on cond(P), enforced at each health check by clamping its eigenvalues.
        n_neighbours: centres whose mean distance sets a node's width.
        linear_terms: append a constant column and the normalised inputs to the RBF features.
        orientation: "rotvec" (rotation vector relative to the mean rotation) or "6d" (first two columns of R).
        windup_factor: trace(P) may grow to at most this multiple of its value after `fit`.
        noise_memory: effective number of recent samples in the residual-variance average.
        check_every: updates between eigenvalue health checks of P (one 218 x 218 `eigh`, ~5 ms single-threaded).
    """

    def __init__(self, n_inputs: int = 17, n_nodes: int = 200, *, forgetting: float = 1.0, ridge: float = 1e-4,
                 width_scale: float = 3.0, seed: int = 0, max_condition: float = 1e10, n_neighbours: int = 5,
                 linear_terms: bool = True, orientation: str = "rotvec", windup_factor: float = 100.0,
                 noise_memory: float = 200.0, check_every: int = 1000):
        def need(ok, name: str, want: str, got) -> None:
            try:
                good = bool(ok())
            except (TypeError, ValueError):
                good = False
            if not good:
                raise ELMError(f"{name}: expected {want}, got {got!r}")

        def is_int(v, low: int) -> bool:
            return isinstance(v, (int, np.integer)) and v >= low

        need(lambda: is_int(n_inputs, 1), "n_inputs", "an int >= 1", n_inputs)
        need(lambda: is_int(n_nodes, 1), "n_nodes", "an int >= 1", n_nodes)
        need(lambda: 0.0 < float(forgetting) <= 1.0, "forgetting", "a float in (0, 1]", forgetting)
        need(lambda: 0.0 < float(ridge) < np.inf, "ridge", "a finite float > 0", ridge)
        need(lambda: 0.0 < float(width_scale) < np.inf, "width_scale", "a finite float > 0", width_scale)
        need(lambda: float(max_condition) > 1.0, "max_condition", "a float > 1", max_condition)
        need(lambda: is_int(n_neighbours, 1), "n_neighbours", "an int >= 1", n_neighbours)
        need(lambda: orientation in ("rotvec", "6d"), "orientation", "'rotvec' or '6d'", orientation)
        need(lambda: float(windup_factor) >= 1.0, "windup_factor", "a float >= 1", windup_factor)
        need(lambda: float(noise_memory) >= 1.0, "noise_memory", "a float >= 1 (samples)", noise_memory)
        need(lambda: is_int(check_every, 1), "check_every", "an int >= 1", check_every)
        self.n_inputs = int(n_inputs)
        self.n_nodes = int(n_nodes)
        self.forgetting = float(forgetting)
        self.ridge = float(ridge)
        self.width_scale = float(width_scale)
        self.seed = int(seed)
        self.max_condition = float(max_condition)
        self.n_neighbours = int(n_neighbours)
        self.linear_terms = bool(linear_terms)
        self.orientation = orientation
        self.windup_factor = float(windup_factor)
        self.noise_memory = float(noise_memory)
        self.check_every = int(check_every)
        self.n_updates = 0
        self._reset()

    def _reset(self) -> None:
        self._beta = self._p = None
        self._in_mean = self._in_std = self._centres = self._centres_sq = self._inv_b = None
        self._pos_mean = self._rot_mean = self._quat_mean = self._quat_left = None
        self._s2 = None
        self._max_trace = np.inf
        self.n_updates = 0

    def __repr__(self) -> str:
        return (f"OnlineELM(n_inputs={self.n_inputs}, n_nodes={self.n_nodes}, forgetting={self.forgetting}, "
                f"ridge={self.ridge}, orientation={self.orientation!r}, fitted={self.fitted}, "
                f"n_updates={self.n_updates})")

    # ------------------------------------------------------------------ properties
    @property
    def fitted(self) -> bool:
        return self._beta is not None

    @property
    def n_features(self) -> int:
        """Columns of Phi: RBF nodes, plus 1 + n_inputs with `linear_terms`."""
        return self.n_nodes + (1 + self.n_inputs if self.linear_terms else 0)

    @property
    def n_outputs(self) -> int:
        return 6 if self.orientation == "rotvec" else 9

    @property
    def beta(self) -> np.ndarray:
        """(n_features, n_outputs) output weights (a copy)."""
        self._need_fit("beta")
        return self._beta.copy()

    @property
    def covariance(self) -> np.ndarray:
        """(n_features, n_features) P = K^-1, the inverse (weighted, regularised) Gram matrix (a copy)."""
        self._need_fit("covariance")
        return self._p.copy()

    @property
    def residual_variance(self) -> np.ndarray:
        """(n_outputs,) current residual variance s_j^2 per output (mm^2 for position, rad^2 / unit^2 after)."""
        self._need_fit("residual_variance")
        return self._s2.copy()

    def _need_fit(self, what: str) -> None:
        if self._beta is None:
            raise ELMError(f"OnlineELM.{what}: the model is not fitted; call fit(shifts_pm, target_from_tip) first")

    # ------------------------------------------------------------------ features and targets
    def _check_inputs(self, shifts_pm, name: str = "shifts_pm") -> tuple[np.ndarray, bool]:
        arr = np.asarray(shifts_pm, dtype=np.float64)
        single = arr.ndim == 1
        x = check_shape(arr[None] if single else arr, f"M {self.n_inputs}", name=name)
        return x, single

    def hidden(self, shifts_pm) -> np.ndarray:
        """Hidden-layer output Phi (eq. 3.4 with RBF nodes, eq. 3.3 with its minus sign).

        Args:
            shifts_pm: (n_inputs,) or (M, n_inputs) wavelength shifts, pm.

        Returns:
            (M, n_features) features: RBF nodes, then (with `linear_terms`) 1 and the normalised shifts.
        """
        self._need_fit("hidden")
        x, _ = self._check_inputs(shifts_pm)
        return self._features((x - self._in_mean) / self._in_std)

    def _features(self, xn: np.ndarray) -> np.ndarray:
        # ||x - a||^2 = ||x||^2 - 2 x.a + ||a||^2 by one GEMM; clipped at 0 against cancellation
        d2 = np.sum(xn * xn, axis=1)[:, None] - 2.0 * (xn @ self._centres.T) + self._centres_sq[None, :]
        rbf = np.exp(-np.maximum(d2, 0.0) * self._inv_b[None, :])
        if not self.linear_terms:
            return rbf
        return np.concatenate([rbf, np.ones((len(xn), 1)), xn], axis=1)

    def _features_one(self, x: np.ndarray) -> np.ndarray:
        xn = (x - self._in_mean) / self._in_std
        diff = self._centres - xn
        rbf = np.exp(-np.einsum("ij,ij->i", diff, diff) * self._inv_b)
        if not self.linear_terms:
            return rbf
        return np.concatenate([rbf, (1.0,), xn])

    def targets(self, target_from_tip) -> np.ndarray:
        """Regression targets of poses: position - mean (3), then rotvec of R_mean^T R (3) or R[:, :2] (6).

        Args:
            target_from_tip: (4, 4) or (M, 4, 4) rigid transforms, mm.

        Returns:
            (M, n_outputs) float64.
        """
        self._need_fit("targets")
        poses, _ = self._check_poses(target_from_tip)
        return self._encode(poses)

    def _check_poses(self, target_from_tip, name: str = "target_from_tip") -> tuple[np.ndarray, bool]:
        poses = check_transform(target_from_tip, name=name)  # shape (..., 4, 4), finite, rigid
        if poses.ndim not in (2, 3):
            raise ShapeError(f"{name}: expected shape (4, 4) or (M, 4, 4), got {poses.shape}")
        single = poses.ndim == 2
        return (poses[None] if single else poses), single

    def _encode(self, poses: np.ndarray) -> np.ndarray:
        pos = poses[:, :3, 3] - self._pos_mean
        rot = poses[:, :3, :3]
        if self.orientation == "rotvec":
            ori = _rotvec_from_matrix(self._rot_mean.T @ rot)
        else:
            ori = np.concatenate([rot[:, :, 0], rot[:, :, 1]], axis=1)
        return np.concatenate([pos, ori], axis=1)

    def _decode_quat(self, ori: np.ndarray) -> np.ndarray:
        """(M, 3 or 6) regressed orientation -> (M, 4) unit xyzw quaternions in the mean's hemisphere."""
        if self.orientation == "rotvec":
            quat = _quat_xyzw_from_rotvec(ori) @ self._quat_left.T  # q_mean * q_rel, i.e. R = R_mean R_rel
            quat /= np.sqrt(np.einsum("ij,ij->i", quat, quat))[:, None]
        else:
            quat = Rotation.from_matrix(_gram_schmidt(ori)).as_quat()
        return np.where((quat @ self._quat_mean)[:, None] < 0.0, -quat, quat)

    # ------------------------------------------------------------------ fit
    def fit(self, shifts_pm, target_from_tip) -> "OnlineELM":
        """Initial ELM fit (eqs. 3.5-3.9 with ridge): centres, widths, normalisation, beta, P, residual variance.

        Args:
            shifts_pm: (N, n_inputs) wavelength shifts, pm; N >= 10 (N < n_nodes is fine thanks to the ridge).
            target_from_tip: (N, 4, 4) tip poses in the target frame (e.g. SLAM map or robot base), mm.

        Returns:
            self, fitted; any previous fit and updates are discarded.

        Raises:
            ShapeError: wrong shapes, NaN/inf, or N differing between the arguments.
            FrameError: a pose that is not rigid.
            ELMError: fewer than 10 samples.
        """
        x, single = self._check_inputs(shifts_pm)
        poses, single_pose = self._check_poses(target_from_tip)
        if single or single_pose:
            raise ELMError(f"fit: needs a block of samples, got shifts_pm {np.shape(shifts_pm)} and "
                           f"target_from_tip {np.shape(target_from_tip)}; use update() for one sample")
        if len(x) != len(poses):
            raise ShapeError(f"target_from_tip: expected {len(x)} poses (one per row of shifts_pm), got {len(poses)}")
        if len(x) < _MIN_FIT_SAMPLES:
            raise ELMError(f"fit: expected at least {_MIN_FIT_SAMPLES} samples, got {len(x)}")
        self._reset()
        n = len(x)
        rng = np.random.default_rng(self.seed)

        self._in_mean = x.mean(axis=0)
        std = x.std(axis=0)
        self._in_std = np.where(std < _MIN_STD_PM, 1.0, std)
        xn = (x - self._in_mean) / self._in_std

        pool = xn
        if n < 2 * self.n_nodes:  # pad with jittered copies so that k-means++ finds n_nodes distinct centres
            nn = cKDTree(xn).query(xn, k=2)[0][:, 1]
            scale = 0.5 * float(np.median(nn[nn > 0])) if np.any(nn > 0) else 0.1
            extra = xn[rng.integers(n, size=2 * self.n_nodes - n)]
            pool = np.concatenate([xn, extra + rng.normal(scale=scale / np.sqrt(self.n_inputs), size=extra.shape)])
        self._centres = _kmeanspp(pool, self.n_nodes, rng)
        self._centres_sq = np.sum(self._centres**2, axis=1)
        if self.n_nodes > 1:
            dc = cdist(self._centres, self._centres)
            np.fill_diagonal(dc, np.inf)
            k = min(self.n_neighbours, self.n_nodes - 1)
            spacing = np.mean(np.sort(dc, axis=1)[:, :k], axis=1)
        else:
            spacing = np.full(1, float(np.sqrt(self.n_inputs)))
        spacing = np.maximum(spacing, 1e-6)
        self._inv_b = 1.0 / (self.width_scale * spacing) ** 2  # b_i = (width_scale * spacing_i)^2, eq. 3.3

        self._pos_mean = poses[:, :3, 3].mean(axis=0)
        mean_rot = Rotation.from_matrix(poses[:, :3, :3]).mean()
        self._rot_mean = mean_rot.as_matrix()
        quat_mean = mean_rot.as_quat()
        self._quat_mean = -quat_mean if quat_mean[3] < 0 else quat_mean  # w >= 0: outputs near the mean have w >= 0
        self._quat_left = _quat_left_matrix(self._quat_mean)
        y = self._encode(poses)

        h = self._features(xn)
        gram = h.T @ h
        gram[np.diag_indices_from(gram)] += self.ridge
        chol = scipy.linalg.cho_factor(gram, lower=True)
        self._beta = scipy.linalg.cho_solve(chol, h.T @ y)
        p = scipy.linalg.cho_solve(chol, np.eye(len(gram)))
        self._p = 0.5 * (p + p.T)

        # residual variance from leave-one-out residuals e_i / (1 - h_ii), each normalised by its predictive
        # factor 1 + h_ii / (1 - h_ii) = 1 / (1 - h_ii): s^2 = mean(e^2 / (1 - h_ii))
        lev = np.clip(np.einsum("ij,ij->i", h @ self._p, h), 0.0, 1.0 - 1e-9)
        resid = y - h @ self._beta
        self._s2 = np.mean(resid**2 / (1.0 - lev)[:, None], axis=0)

        self._health_check()
        self._max_trace = self.windup_factor * float(np.trace(self._p))
        logger.debug("ELM fit: %d samples, %d features, LOO position RMS %.3f mm", n, self.n_features,
                     float(np.sqrt(self._s2[:3].sum())))
        return self

    # ------------------------------------------------------------------ online update
    def update(self, shifts_pm, target_from_tip) -> None:
        """Online sequential update (eqs. 3.10-3.17, corrected; see the module docstring).

        Args:
            shifts_pm: (n_inputs,) one sample, or (M, n_inputs) a chunk in time order, pm.
            target_from_tip: (4, 4) or (M, 4, 4) matching poses, mm.

        A chunk gives the same beta and P as M single updates (Woodbury identity, one M x M Cholesky solve);
        with w < 1 the sample j of a chunk gets weight w^(M-1-j). When the wind-up bound would be crossed the
        chunk is applied sample by sample, where the bound acts exactly. The residual-variance average of a chunk
        uses its residuals against the weights before the chunk (single updates: each against the previous one).

        Raises:
            ELMError: not fitted.
            ShapeError: wrong shapes, NaN/inf, or counts that differ.
            FrameError: a pose that is not rigid.
        """
        self._need_fit("update")
        x, single = self._check_inputs(shifts_pm)
        poses, single_pose = self._check_poses(target_from_tip)
        if len(x) != len(poses) or single != single_pose:
            raise ShapeError(f"target_from_tip: expected {'one (4, 4) pose' if single else f'({len(x)}, 4, 4)'} "
                             f"matching shifts_pm {np.shape(shifts_pm)}, got {np.shape(target_from_tip)}")
        y = self._encode(poses)
        if len(x) == 1:
            self._update_one(self._features_one(x[0]), y[0])
        else:
            self._update_chunk(self._features((x - self._in_mean) / self._in_std), y)

    def _update_one(self, h: np.ndarray, y: np.ndarray) -> None:
        p = self._p
        ph = p @ h
        q = float(h @ ph)
        err = y - h @ self._beta  # a-priori residual
        w = self.forgetting
        if w < 1.0:
            w = self._bounded_forgetting(float(np.trace(p)), float(ph @ ph), q)
        denom = w + q
        self._beta += np.outer(ph / denom, err)
        u = ph / np.sqrt(denom)
        p -= np.outer(u, u)  # exactly symmetric: outer(u, u)[i, j] == outer(u, u)[j, i]
        if w != 1.0:
            p *= 1.0 / w
        rho = 1.0 - 1.0 / self.noise_memory
        self._s2 = rho * self._s2 + (1.0 - rho) * err**2 / (1.0 + q / w)
        self._count(1)

    def _bounded_forgetting(self, trace: float, a: float, q: float) -> float:
        """Smallest factor in [w, 1] keeping trace(P_k) = (trace - a / (f + q)) / f under the wind-up bound."""
        w, cap = self.forgetting, self._max_trace
        if (trace - a / (w + q)) / w <= cap:
            return w
        # cap f^2 + (cap q - trace) f - (trace q - a) = 0, the positive root; f = 1 never raises the trace
        b = cap * q - trace
        c = trace * q - a
        f = (-b + np.sqrt(b * b + 4.0 * cap * c)) / (2.0 * cap)
        return float(min(max(f, w), 1.0))

    def _update_chunk(self, h: np.ndarray, y: np.ndarray) -> None:
        m = len(h)
        w = self.forgetting
        p_prior = self._p if w == 1.0 else self._p * w ** (-m)  # P' = (w^M K)^-1
        php = p_prior @ h.T  # (F, M)
        s = h @ php  # H P' H^T
        if w != 1.0:
            s[np.diag_indices(m)] += w ** (-(m - 1 - np.arange(m)))  # W^-1, W = diag(w^(M-1-j))
        else:
            s[np.diag_indices(m)] += 1.0
        q_prior = np.einsum("ij,ji->i", h, php) * (w**m)  # h^T P h before the chunk, for the noise average
        try:
            chol = scipy.linalg.cho_factor(s, lower=True)
        except np.linalg.LinAlgError:
            chol = None
        if chol is not None:
            gain_t = scipy.linalg.cho_solve(chol, np.ascontiguousarray(php.T))  # (M, F) = S^-1 H P'
            p_new = p_prior - php @ gain_t
            p_new = 0.5 * (p_new + p_new.T)
        if chol is None or (w < 1.0 and np.trace(p_new) > self._max_trace):
            for hj, yj in zip(h, y):  # the bound acts per sample
                self._update_one(hj, yj)
            return
        err = y - h @ self._beta
        self._beta += gain_t.T @ err  # P_new H^T W (Y - H beta) = P' H^T S^-1 (Y - H beta)
        self._p = p_new
        rho = 1.0 - 1.0 / self.noise_memory
        weights = (1.0 - rho) * rho ** (m - 1 - np.arange(m))
        self._s2 = rho**m * self._s2 + weights @ (err**2 / (1.0 + q_prior / w)[:, None])
        self._count(m)

    def _count(self, m: int) -> None:
        before = self.n_updates
        self.n_updates += m
        if self.n_updates // self.check_every != before // self.check_every:
            self._health_check()

    def _health_check(self) -> None:
        """Symmetrise P and clamp its eigenvalues into [lambda_max / max_condition, lambda_max]."""
        p = 0.5 * (self._p + self._p.T)
        evals, evecs = np.linalg.eigh(p)
        top = float(evals[-1])
        if not np.isfinite(top) or top <= 0.0:
            raise ELMError(f"covariance P lost positive definiteness (largest eigenvalue {top!r}); refit the model")
        floor = top / self.max_condition
        if evals[0] < floor:
            logger.debug("ELM health check: cond(P) %.3g > %.3g, clamping", top / max(evals[0], 1e-300),
                         self.max_condition)
            evals = np.maximum(evals, floor)
            p = (evecs * evals) @ evecs.T
            p = 0.5 * (p + p.T)
        self._p = p

    # ------------------------------------------------------------------ prediction
    def predict(self, shifts_pm) -> PosePrediction:
        """Tip pose from wavelength shifts (eq. 3.8) with a predictive 1-sigma.

        Args:
            shifts_pm: (n_inputs,) or (M, n_inputs) wavelength shifts, pm.

        Returns:
            PosePrediction with N = 1 or M rows.

        Raises:
            ELMError: not fitted.
            ShapeError: wrong shape or NaN/inf.
        """
        self._need_fit("predict")
        x, single = self._check_inputs(shifts_pm)
        h = self._features_one(x[0])[None] if single else self._features((x - self._in_mean) / self._in_std)
        out = h @ self._beta
        q = np.einsum("ij,ij->i", h @ self._p, h)
        var = self._s2[None, :] * (1.0 + np.maximum(q, 0.0))[:, None]
        pos = out[:, :3] + self._pos_mean
        quat = self._decode_quat(out[:, 3:])
        ori_var = var[:, 3:].sum(axis=1) * (1.0 if self.orientation == "rotvec" else 0.75)
        return PosePrediction(position_mm=pos, quat_xyzw=quat, position_std_mm=np.sqrt(var[:, :3].sum(axis=1)),
                              orientation_std_deg=np.degrees(np.sqrt(ori_var)))

    # ------------------------------------------------------------------ persistence
    _CONFIG = ("n_inputs", "n_nodes", "forgetting", "ridge", "width_scale", "seed", "max_condition", "n_neighbours",
               "linear_terms", "orientation", "windup_factor", "noise_memory", "check_every")
    _ARRAYS = ("beta", "p", "in_mean", "in_std", "centres", "inv_b", "pos_mean", "rot_mean", "quat_mean", "s2")

    def state_dict(self) -> dict[str, np.ndarray]:
        """Everything needed to restore the model, as numpy arrays (`np.savez(path, **elm.state_dict())`)."""
        d = {"version": np.array(_STATE_VERSION), "n_updates": np.array(self.n_updates),
             "max_trace": np.array(self._max_trace), "fitted": np.array(self.fitted)}
        for key in self._CONFIG:
            d[key] = np.array(getattr(self, key))
        if self.fitted:
            for key in self._ARRAYS:
                d[key] = np.array(getattr(self, "_" + key))
        return d

    @classmethod
    def from_state_dict(cls, state) -> "OnlineELM":
        """Rebuild a model from `state_dict()` output (a dict or an `np.load` of an .npz file)."""
        try:
            version = int(state["version"])
            if version != _STATE_VERSION:
                raise ELMError(f"state: expected version {_STATE_VERSION}, got {version}")
            cfg = {k: np.asarray(state[k]).item() for k in cls._CONFIG}
            elm = cls(**cfg)
            elm.n_updates = int(state["n_updates"])
            elm._max_trace = float(state["max_trace"])
            if bool(state["fitted"]):
                for key in cls._ARRAYS:
                    setattr(elm, "_" + key, np.array(state[key], dtype=np.float64))
        except KeyError as exc:
            raise ELMError(f"state: missing key {exc.args[0]!r}") from None
        if elm.fitted:
            elm._centres_sq = np.sum(elm._centres**2, axis=1)
            elm._quat_left = _quat_left_matrix(elm._quat_mean)
            expect = {"beta": (elm.n_features, elm.n_outputs), "p": (elm.n_features, elm.n_features),
                      "centres": (elm.n_nodes, elm.n_inputs)}
            for key, shape in expect.items():
                if getattr(elm, "_" + key).shape != shape:
                    raise ELMError(f"state: {key} expected shape {shape}, got {getattr(elm, '_' + key).shape}")
        return elm


def synthetic_fbg_dataset(n: int, *, seed: int = 0, noise_pm: float = 1.0, offset_pm: float = 0.0,
                          max_bend_deg: float = 60.0, max_elongation: float = 0.08) -> tuple[np.ndarray, np.ndarray]:
    """A smooth stand-in for the robot twin: 17 FBG shifts and tip poses of a constant-curvature soft robot.

    Latent configuration: bend vector (theta cos phi, theta sin phi) uniform in a disc of radius `max_bend_deg`
    and elongation e uniform in [0, max_elongation], on a 90 mm body of radius 10 mm. The fibre is wound at
    75.3 deg (16.5 mm pitch, thesis 3.3.1); grating i sits at fibre position u_i = 20 (i - 8) mm. Silicone axial
    strain e - theta R / L0 cos(angle_i - phi), hoop strain by incompressibility (stretch^-1/2), fibre strain
    |F t| - 1, transfer to glass 0.05 (0.035 in compression) with tanh saturation at 0.8 %, 1.2 pm per microstrain.

    Args:
        n: number of samples.
        seed: RNG seed.
        noise_pm: std of white noise added to each shift, pm.
        offset_pm: common offset added to every shift (a temperature step: ~10 pm / K), pm.

    Returns:
        shifts_pm (n, 17) and base_from_tip (n, 4, 4), mm.
    """
    rng = np.random.default_rng(seed)
    length0, radius, alpha = 90.0, 10.0, np.arctan(2 * np.pi * 10.0 / 16.5)
    r = np.radians(max_bend_deg) * np.sqrt(rng.uniform(size=n))
    phi = rng.uniform(-np.pi, np.pi, size=n)
    elong = rng.uniform(0.0, max_elongation, size=n)
    u = 20.0 * (np.arange(17) - 8)
    angle = u * np.sin(alpha) / radius
    eps_a = elong[:, None] - r[:, None] * radius / length0 * np.cos(angle[None, :] - phi[:, None])
    lam_a = 1.0 + eps_a
    lam_c = lam_a**-0.5
    eps_f = np.hypot(lam_a * np.cos(alpha), lam_c * np.sin(alpha)) - 1.0
    eta = np.where(eps_f >= 0, 0.05, 0.035)
    glass = 0.008 * np.tanh(eta * eps_f / 0.008)
    shifts = 1.2e6 * glass + offset_pm + rng.normal(scale=noise_pm, size=(n, 17))

    length = length0 * (1.0 + elong)
    theta = r
    lateral = length * (theta / 2) * np.sinc(theta / 2 / np.pi) ** 2  # L (1 - cos theta) / theta
    axial = length * np.sinc(theta / np.pi)  # L sin theta / theta
    pos = np.stack([np.cos(phi) * lateral, np.sin(phi) * lateral, axial], axis=1)
    rot = Rotation.from_euler("zyz", np.stack([-phi, theta, phi], axis=1)).as_matrix()  # Rz(phi) Ry(theta) Rz(-phi)
    return shifts, make_transform(rot, pos)
