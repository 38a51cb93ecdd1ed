"""Metric scale from EM-tracked motion, and a motion-compensated temporal depth filter (numpy).

The thesis's depth is per-frame and flickers (MAE 1.13 +- 1.00 mm along a forward-backward path,
section 4.4.2), and its scale is fixed by the 25 mm range of the virtual camera, which does not hold
for other anatomies (section 4.4.1: "an external tracking device [could calibrate] the scaling
factor"). Both are solved here with the known camera motion from the EM tracker
(`world_from_camera = world_from_sensor @ sensor_from_camera`, eq. 4.1).

* `warp_depth(depth_src, camera, dst_from_src)`: forward warp of a z-depth map into another view of
  the same camera: back-project every pixel (`CameraModel.pixel_rays`, lens distortion removed),
  transform, project (with distortion); z-buffer splat onto the 4 pixels around each projection
  (one scatter-min, `np.minimum.at`: the nearest surface wins, which also closes the holes of a forward
  motion up to 2x zoom); then
  `refine` fixed-point steps make the value exact at each pixel centre for smooth surfaces: the
  destination ray at the current depth is carried back into the source view, the source point map is
  sampled there (bilinear) and carried forward again; a step that changes the depth by more than 25 %
  (a depth edge) is not taken, and a pixel whose carried-back ray finds no source data (beyond the
  source image, next to invalid pixels) is dropped. `DepthWarper` keeps a source's point map between
  warps into many views (the live chain: one depth estimate, every frame until the next).
* `estimate_scale_from_motion(depth_prev, depth_curr, camera, prev_from_curr)`: predictions are right
  up to one unknown factor s (true = s * pred). With the metric motion (R, t) known, s is the value
  for which the current prediction, scaled by s, back-projected and moved into the previous view,
  lands on the previous prediction scaled by s, in prediction units:
      r_i(s) = (d_prev(pi(X_i)) - z(X_i) / s) / a_i,   X_i = R (s P_i) + t,  a_i = z(R P_i),
  P_i = d_curr,i ray_i (the noise of both maps then does not scale with s), and symmetrically for the
  previous pixels moved into the current view (second-order biases cancel between the directions);
  minimised robustly (bounded loss rho(r) = r^2 / (r^2 + tau^2), tau = 5 % on a grid of log s over
  `scale_bounds`, then max(tau, 3 robust sigmas of the residuals) in a bounded Brent refinement); its
  standard error comes from 8 interleaved pixel subsets fitted separately. The translation carries
  the scale; with none (pure rotation) s is undetermined and `well_determined` is False. A depth map only
  constrains s where depth changes with the motion (forward motion, or lateral motion over a
  non-fronto-parallel surface).
* `TemporalDepthFilter(camera, alpha, max_rel_diff)`: per frame, warp the previous fused depth (and
  its per-pixel weight) into the current view with the known motion and fuse:
      agree = |d_new - d_warp| <= max_rel_diff * d_warp
      a = max(1 / (w_warp + 1), alpha);  d = d_warp + a (d_new - d_warp);  w = w_warp + 1
  (a running mean over the first frames, then an exponential average with weight alpha), else
  d = d_new, w = 1 (disocclusion, new surface, or a real change). For i.i.d. per-frame noise the
  steady-state std falls by sqrt(alpha / (2 - alpha)): 3x for alpha = 0.2. Invalid (NaN) input
  stays NaN. State is explicit (`state`, `reset()`); apply the scale correction before filtering.

Frames: `prev_from_curr = inv(world_from_prev) @ world_from_curr` for camera poses in any common
world frame (EM), mm.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import map_coordinates
from scipy.optimize import minimize_scalar

from endoar.errors import ShapeError
from endoar.geometry.camera import CameraModel
from endoar.geometry.transforms import check_transform, invert_transform

__all__ = [
    "warp_depth",
    "warp_depth_between",
    "DepthWarper",
    "ScaleEstimate",
    "estimate_scale_from_motion",
    "estimate_scale_from_sequence",
    "TemporalDepthFilter",
]

logger = logging.getLogger(__name__)

_REFINE_MAX_STEP = 0.25  # relative depth change above which a refinement step is refused (depth edge)


def _check_depth(depth, camera: CameraModel, name: str) -> np.ndarray:
    d = np.asarray(depth, dtype=np.float64)
    if d.shape != (camera.height, camera.width):
        raise ShapeError(f"{name}: expected shape {(camera.height, camera.width)} (camera image_size {camera.image_size}), got {d.shape}")
    return d


def _point_map(depth: np.ndarray, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 3) points in the camera frame (NaN where invalid) and the (H, W) validity."""
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(depth) & (depth > 0) & np.isfinite(rays[..., 0])
    pts = np.where(valid[..., None], rays * np.where(valid, depth, 0.0)[..., None], np.nan)
    return pts, valid


def _sample(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear samples of (H, W) or (H, W, C) `image` at (N, 2) pixels (u, v), NaN-aware.

    The image spans [-0.5, size - 0.5] (pixel centres at integers): samples within the outer half
    pixel take the border value; beyond, NaN. NaN pixels are left out of the interpolation (weights
    renormalised); a sample whose valid neighbours carry less than half the weight is NaN.
    """
    h, w = image.shape[:2]
    u, v = uv[:, 0], uv[:, 1]
    with np.errstate(invalid="ignore"):
        inside = (u >= -0.5) & (u <= w - 0.5) & (v >= -0.5) & (v <= h - 0.5)
    coords = [np.where(inside, np.clip(v, 0, h - 1), 0.0), np.where(inside, np.clip(u, 0, w - 1), 0.0)]
    valid = np.isfinite(image if image.ndim == 2 else image[..., 0])
    weight = map_coordinates(valid.astype(np.float64), coords, order=1, mode="nearest", prefilter=False)
    ok = inside & (weight >= 0.5)
    chans = [image] if image.ndim == 2 else [image[..., c] for c in range(image.shape[-1])]
    out = []
    for ch in chans:
        val = map_coordinates(np.where(valid, ch, 0.0), coords, order=1, mode="nearest", prefilter=False)
        out.append(np.where(ok, val / np.where(ok, weight, 1.0), np.nan))
    return out[0] if image.ndim == 2 else np.stack(out, axis=-1)


def _apply(b_from_a: np.ndarray, pts: np.ndarray) -> np.ndarray:
    # einsum, not matmul: no BLAS threads (they spin badly on an oversubscribed machine).
    return np.einsum("ij,nj->ni", b_from_a[:3, :3], pts) + b_from_a[:3, 3]


def _transform_cols(b_from_a: np.ndarray, x, y, z) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """b_from_a applied to points given as coordinate columns (contiguous 1-D arrays: no strided (N, 3) work)."""
    r, t = b_from_a[:3, :3], b_from_a[:3, 3]
    return tuple(r[i, 0] * x + r[i, 1] * y + r[i, 2] * z + t[i] for i in range(3))


def _project_cols(camera: CameraModel, x, y, z) -> tuple[np.ndarray, np.ndarray]:
    """`camera.project` (with distortion) of points given as columns: (u, v), px; NaN where z <= 0."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_z = np.where(z > 0, 1.0 / np.where(z > 0, z, 1.0), np.nan)
    xn, yn = x * inv_z, y * inv_z
    if camera.has_distortion:
        xn, yn = camera._distort_xy(xn, yn)
    return camera.fx * xn + camera.cx, camera.fy * yn + camera.cy


class _Source:
    """A source depth map prepared once for any number of warps out of it (`DepthWarper` keeps one).

    Attributes:
        depth: the (H, W) map it was made from (the cache key, by identity; never mutated).
        idx: (N,) int64 flat indices of its valid pixels, ascending.
        x, y, z: (N,) float64 their points, mm, source camera frame (columns).
        maps: (3, H * W) float64 the point map, 0 where invalid (the refinement samples it).
        valid: (H * W,) float64 1 where valid, else 0.
    """

    __slots__ = ("depth", "idx", "x", "y", "z", "maps", "valid")

    def __init__(self, depth_src: np.ndarray, rays: np.ndarray) -> None:
        self.depth = depth_src
        d = np.asarray(depth_src, dtype=np.float64).ravel()
        rx, ry = rays[..., 0].ravel(), rays[..., 1].ravel()
        with np.errstate(invalid="ignore"):
            valid = np.isfinite(d) & (d > 0) & np.isfinite(rx)
        dz = np.where(valid, d, 0.0)
        self.maps = np.stack([np.where(valid, rx, 0.0) * dz, np.where(valid, ry, 0.0) * dz, dz])
        self.valid = valid.astype(np.float64)
        self.idx = np.flatnonzero(valid)
        self.x, self.y, self.z = (np.ascontiguousarray(m[self.idx]) for m in self.maps)


def _bilinear(packed: np.ndarray, u: np.ndarray, v: np.ndarray, h: int, w: int) -> np.ndarray:
    """NaN-aware bilinear samples of a flat (H * W,) map at pixels (u, v), as `_sample` does.

    `packed` is (H * W,) complex128: the map (0 where invalid) + 1j * its validity (0 / 1), so one gather
    reads both and a real weight scales both parts exactly as two real arrays would. Inside
    [-0.5, size - 0.5] the coordinates are clamped to the pixel centres (the border value in the outer half
    pixel); beyond, NaN; a sample whose valid neighbours carry less than half the weight is NaN.
    """
    with np.errstate(invalid="ignore"):
        inside = (u >= -0.5) & (u <= w - 0.5) & (v >= -0.5) & (v <= h - 0.5)
    uc = np.where(inside, np.clip(u, 0, w - 1), 0.0)
    vc = np.where(inside, np.clip(v, 0, h - 1), 0.0)
    j0, i0 = np.floor(uc), np.floor(vc)
    fu, fv = uc - j0, vc - i0
    j0, i0 = j0.astype(np.intp), i0.astype(np.intp)
    l00 = i0 * w + j0
    l01 = l00 + (j0 < w - 1)
    l10 = l00 + np.where(i0 < h - 1, w, 0)
    l11 = l10 + (j0 < w - 1)
    gu = 1.0 - fu
    w00, w01, w10, w11 = (1.0 - fv) * gu, (1.0 - fv) * fu, fv * gu, fv * fu
    acc = w00 * packed[l00] + w01 * packed[l01] + w10 * packed[l10] + w11 * packed[l11]
    vsum, wsum = acc.real, acc.imag
    ok = inside & (wsum >= 0.5)
    return np.where(ok, vsum / np.where(ok, wsum, 1.0), np.nan)


def _warp_prepared(src: _Source, camera: CameraModel, dst_from_src, rays: np.ndarray, refine: int,
                   with_source: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
    """Core of `warp_depth` (module doc) on a prepared source; `rays` (H, W, 3) of `camera.pixel_rays()`.

    The z-buffer is one scatter-min of the splatted depths (`np.minimum.at`): the nearest surface wins, as
    a splat in ascending depth order does; a destination pixel's source is the lowest flat index among the
    source pixels whose splat won there (the first of them in that order).

    Returns:
        (depth_dst (H, W) float64, NaN where none; source flat index (H, W) int64 or -1, None without
        `with_source`).
    """
    h, w = camera.height, camera.width
    n_pix = h * w
    out = np.full(n_pix, np.nan)
    source = np.full(n_pix, -1, dtype=np.int64) if with_source else None
    if src.idx.size == 0:
        return out.reshape(h, w), None if source is None else source.reshape(h, w)
    t = np.asarray(dst_from_src, dtype=np.float64)
    xd, yd, zd = _transform_cols(t, src.x, src.y, src.z)
    u, v = _project_cols(camera, xd, yd, zd)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(u) & np.isfinite(v) & (zd > 0)
    # far outside stays outside, and fits int64; points not projected go to a spare bin (index n_pix)
    bound = max(w, h) + 2.0
    u0 = np.floor(np.clip(np.where(ok, u, -2.0), -2.0, bound)).astype(np.int64)
    v0 = np.floor(np.clip(np.where(ok, v, -2.0), -2.0, bound)).astype(np.int64)
    zc = np.where(ok, zd, np.inf)
    base = v0 * w + u0
    in_u = ((u0 >= 0) & (u0 < w), (u0 >= -1) & (u0 < w - 1))  # u0 + du inside, du = 0, 1
    in_v = ((v0 >= 0) & (v0 < h), (v0 >= -1) & (v0 < h - 1))
    lin = np.concatenate([np.where(in_u[du] & in_v[dv], base + (du + dv * w), n_pix)
                          for du in (0, 1) for dv in (0, 1)])
    zc4 = np.tile(zc, 4)
    zbuf = np.full(n_pix + 1, np.inf)
    np.minimum.at(zbuf, lin, zc4)
    zbuf = zbuf[:n_pix]
    hit = np.flatnonzero(zbuf < np.inf)
    out[hit] = zbuf[hit]
    if with_source:
        win = np.flatnonzero((lin < n_pix) & (zc4 == np.append(zbuf, np.inf)[lin]))
        first = np.full(n_pix + 1, np.iinfo(np.int64).max, dtype=np.int64)
        np.minimum.at(first, lin[win], src.idx[win % src.idx.size])
        source[hit] = first[hit]
    if refine > 0:
        src_from_dst = invert_transform(t)
        zk = out[hit]
        rx, ry = rays[..., 0].ravel()[hit], rays[..., 1].ravel()[hit]
        r2, t2 = t[2, :3], float(t[2, 3])
        # z in the destination of the sampled source point = sample of the map r2 . P + t2 (linear in P)
        packed = np.empty(n_pix, dtype=np.complex128)
        packed.real = r2[0] * src.maps[0] + r2[1] * src.maps[1] + r2[2] * src.maps[2]
        packed.imag = src.valid
        for it in range(refine):
            xs, ys, zs = _transform_cols(src_from_dst, rx * zk, ry * zk, zk)
            us, vs = _project_cols(camera, xs, ys, zs)
            z_new = _bilinear(packed, us, vs, h, w) + t2
            if it == 0:
                # No source data around the carried-back ray (beyond the source image or next to
                # invalid pixels): the splat came from a neighbour and cannot be verified; drop it.
                zk = np.where(np.isfinite(z_new), zk, np.nan)
            with np.errstate(invalid="ignore"):
                step_ok = np.isfinite(z_new) & (np.abs(z_new - zk) <= _REFINE_MAX_STEP * zk)
            zk = np.where(step_ok, z_new, zk)
        out[hit] = zk
        if with_source:
            source[hit[~np.isfinite(zk)]] = -1
    return out.reshape(h, w), None if source is None else source.reshape(h, w)


def _warp(depth_src, camera, dst_from_src, rays, refine: int) -> tuple[np.ndarray, np.ndarray]:
    """`warp_depth`'s core; returns (depth_dst (H, W) float64 NaN where none, source flat index or -1)."""
    return _warp_prepared(_Source(depth_src, rays), camera, dst_from_src, rays, refine, with_source=True)


def warp_depth(depth_src_mm, camera: CameraModel, dst_from_src, refine: int = 2) -> np.ndarray:
    """Forward-warp a z-depth map from a source view into a destination view (see module doc).

    Args:
        depth_src_mm: (H, W) z-depth in the source camera, mm; NaN / <= 0 invalid.
        camera: the camera of both views (H, W = camera.height, camera.width).
        dst_from_src: (4, 4) rigid transform source camera frame -> destination camera frame, mm.
        refine: fixed-point refinement steps (0: plain z-buffer splat, values up to ~1 px off).

    Returns:
        (H, W) float32 z-depth in the destination camera, mm; NaN where nothing maps.

    Raises:
        ShapeError: depth not of the camera's size. FrameError: not a rigid transform.
    """
    d = _check_depth(depth_src_mm, camera, "depth_src_mm")
    t = check_transform(dst_from_src, name="dst_from_src")
    rays = camera.pixel_rays()
    out, _ = _warp_prepared(_Source(d, rays), camera, t, rays, int(refine))
    return out.astype(np.float32)


def warp_depth_between(depth_src_mm, camera: CameraModel, world_from_src, world_from_dst, refine: int = 2) -> np.ndarray:
    """`warp_depth` from the two views' tracked poses: dst_from_src = inv(world_from_dst) @ world_from_src.

    Args:
        depth_src_mm: (H, W) z-depth in the source camera, mm.
        camera: the camera of both views.
        world_from_src, world_from_dst: (4, 4) camera poses in a common (tracker/world) frame, mm.
        refine: as `warp_depth`.

    Returns:
        (H, W) float32 z-depth in the destination camera, mm; NaN where nothing maps.
    """
    dst_from_src = invert_transform(check_transform(world_from_dst, name="world_from_dst")) @ check_transform(
        world_from_src, name="world_from_src")
    return warp_depth(depth_src_mm, camera, dst_from_src, refine=refine)


class DepthWarper:
    """`warp_depth_between` for one camera, for a source map that changes less often than the views it goes to.

    The live chain warps one depth estimate into every displayed frame until the next estimate arrives, so
    the source's point map is made once per source map (recognised by identity: do not modify a map after
    handing it over) and the rays once; the last result is handed out again (a copy) while the source and
    `dst_from_src` are unchanged (a still scope). Results equal `warp_depth_between`'s.

    Args:
        camera: the camera of both views (the depth camera).
        refine: refinement steps (`warp_depth`).
    """

    def __init__(self, camera: CameraModel, refine: int = 2) -> None:
        if not isinstance(camera, CameraModel):
            raise ValueError(f"camera: expected a CameraModel, got {type(camera).__name__}")
        self.camera = camera
        self.refine = int(refine)
        self._rays = camera.pixel_rays()
        self._src: _Source | None = None
        self._last: tuple | None = None  # (source map, dst_from_src, refine, result)

    def __call__(self, depth_src_mm, world_from_src, world_from_dst) -> np.ndarray:
        """(H, W) float32 z-depth of `depth_src_mm` (source view, mm) in the destination view, mm; NaN where
        nothing maps. Poses: (4, 4) world_from_camera of the two views, mm."""
        dst_from_src = invert_transform(check_transform(world_from_dst, name="world_from_dst")) @ check_transform(
            world_from_src, name="world_from_src")
        if self._src is None or self._src.depth is not depth_src_mm:
            _check_depth(depth_src_mm, self.camera, "depth_src_mm")
            self._src, self._last = _Source(depth_src_mm, self._rays), None
        last = self._last
        if last is not None and last[2] == self.refine and np.array_equal(last[1], dst_from_src):
            return last[3].copy()
        out = _warp_prepared(self._src, self.camera, dst_from_src, self._rays, self.refine)[0].astype(np.float32)
        self._last = (self._src.depth, dst_from_src, self.refine, out)
        return out.copy()


# -- scale from motion -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ScaleEstimate:
    """Scale factor s (true depth = s * predicted depth) from known camera motion.

    Attributes:
        scale: s (NaN if no valid pixel pair).
        cost: robust mean loss at s, in [0, 1].
        n_points: pixels used (from both frames).
        inlier_fraction: fraction of the used pixels that land in the previous view with |r| < tau.
        median_abs_residual: median |r| (relative depth disagreement) of the landed pixels at s.
        rel_std: standard error of log s (~ relative std of s): spread of the fits on 8 interleaved
            pixel subsets / sqrt(8); optimistic where prediction errors are spatially correlated.
        well_determined: rel_std < `max_rel_std` (False for pure rotation, or a surface whose depth
            maps do not change with the motion).
    """

    scale: float
    cost: float
    n_points: int
    inlier_fraction: float
    median_abs_residual: float
    rel_std: float
    well_determined: bool

    def __float__(self) -> float:
        return float(self.scale)

    def to_dict(self) -> dict:
        return {"scale": float(self.scale), "cost": float(self.cost), "n_points": int(self.n_points),
                "inlier_fraction": float(self.inlier_fraction), "median_abs_residual": float(self.median_abs_residual),
                "rel_std": float(self.rel_std), "well_determined": bool(self.well_determined)}


class _ScaleTerm:
    """Residuals r_i(s) of source pixels moved into a destination view (see module doc)."""

    def __init__(self, d_src, d_dst, dst_from_src, rays, camera, mask, max_points: int):
        pts, valid = _point_map(d_src, rays)
        if mask is not None:
            valid &= mask
        idx = np.flatnonzero(valid)
        if idx.size > max_points:
            idx = idx[np.linspace(0, idx.size - 1, max_points).round().astype(np.int64)]
        self.n = int(idx.size)
        self.rotated = np.einsum("ij,nj->ni", dst_from_src[:3, :3], pts.reshape(-1, 3)[idx])
        self.trans = dst_from_src[:3, 3]
        self.camera = camera
        with np.errstate(divide="ignore", invalid="ignore"):
            # Inverse depth is sampled: bilinear-exact for planes (affine in x/z, y/z).
            self.inv_dst = np.where(np.isfinite(d_dst) & (d_dst > 0), 1.0 / d_dst, np.nan)

    def __call__(self, s: float) -> np.ndarray:
        x = s * self.rotated + self.trans
        a = self.rotated[:, 2]
        # In prediction units (divided by s): the noise of both maps does not scale with s, so the
        # bounded loss cannot trade noise amplitude against alignment (no errors-in-variables bias).
        with np.errstate(invalid="ignore", divide="ignore"):
            r = (1.0 / _sample(self.inv_dst, self.camera.project(x)) - x[:, 2] / s) / a
        r[~((x[:, 2] > 0) & (a > 0))] = np.nan
        return r


def estimate_scale_from_motion(depth_prev_mm, depth_curr_mm, camera: CameraModel, prev_from_curr, mask=None, *,
                               tau: float = 0.05, scale_bounds=(0.05, 20.0), max_points: int = 4096,
                               n_grid: int = 81, max_rel_std: float = 0.02) -> ScaleEstimate:
    """Scale s aligning two up-to-scale depth predictions with the known metric camera motion.

    Args:
        depth_prev_mm: (H, W) predicted z-depth of the previous frame, mm (up to the unknown scale).
        depth_curr_mm: (H, W) predicted z-depth of the current frame, mm (same scale).
        camera: the camera (its size is the maps' size).
        prev_from_curr: (4, 4) current camera frame -> previous camera frame, mm (from EM-tracked
            camera poses: inv(world_from_prev) @ world_from_curr).
        mask: optional (H, W) bool of usable current-frame pixels.
        tau: scale of the bounded loss, relative depth (0.05 = 5 %).
        scale_bounds: (min, max) of s searched.
        max_points: pixels used at most, half from each frame (evenly strided over the valid ones).
        n_grid: log-spaced grid values before refinement.
        max_rel_std: `well_determined` threshold on the standard error of log s.

    Returns:
        `ScaleEstimate`; multiply predictions by `.scale` for metric depth.

    Raises:
        ShapeError: maps not of the camera's size. FrameError: not a rigid transform.
        ValueError: bad tau / bounds.
    """
    d_prev = _check_depth(depth_prev_mm, camera, "depth_prev_mm")
    d_curr = _check_depth(depth_curr_mm, camera, "depth_curr_mm")
    t = check_transform(prev_from_curr, name="prev_from_curr")
    lo, hi = (float(v) for v in scale_bounds)
    if not (0 < lo < hi and math.isfinite(hi)):
        raise ValueError(f"scale_bounds: expected 0 < min < max, got {scale_bounds!r}")
    if not tau > 0:
        raise ValueError(f"tau: expected > 0, got {tau!r}")
    rays = camera.pixel_rays()
    extra = None
    if mask is not None:
        extra = np.asarray(mask)
        if extra.shape != d_curr.shape:
            raise ShapeError(f"mask: expected shape {d_curr.shape}, got {extra.shape}")
        extra = extra.astype(bool)
    half = max(int(max_points) // 2, 1)
    curr_from_prev = invert_transform(t)
    # Both directions (current pixels into the previous view and previous pixels into the current
    # one): the scale sensitivity of the residuals has opposite signs in the two directions while the
    # second-order biases (interpolation of curved surfaces, noise in the moved depth) have the same
    # sign, so they cancel in the joint fit.
    terms = [_ScaleTerm(d_curr, d_prev, t, rays, camera, extra, half),
             _ScaleTerm(d_prev, d_curr, curr_from_prev, rays, camera, extra, half)]
    n_used = sum(term.n for term in terms)
    if n_used == 0:
        return ScaleEstimate(math.nan, math.nan, 0, 0.0, math.nan, math.inf, False)

    def residuals(s: float) -> np.ndarray:
        return np.concatenate([term(s) for term in terms])

    def cost_of(r: np.ndarray, tau_: float) -> float:
        landed = np.isfinite(r)
        if landed.mean() < 0.25:
            return 1.0
        # Mean bounded loss over the pixels that land in the other view: those leaving it carry no
        # information (counting them as outliers would bias s towards fewer pixels leaving).
        r2 = r[landed] ** 2
        return float(np.mean(r2 / (r2 + tau_ * tau_)))

    grid = np.linspace(math.log(lo), math.log(hi), int(n_grid))
    costs = np.array([cost_of(residuals(math.exp(g)), tau) for g in grid])
    best = int(np.argmin(costs))
    r0 = residuals(math.exp(grid[best]))
    landed0 = np.isfinite(r0)
    # Loss scale adapted to the residual noise (3 robust sigmas, at least tau): efficient where the
    # per-pixel noise exceeds tau, still bounded against outliers.
    sigma0 = 1.4826 * float(np.median(np.abs(r0[landed0] - np.median(r0[landed0])))) if landed0.any() else 0.0
    tau_fit = max(tau, 3.0 * sigma0)
    a, b = grid[max(best - 2, 0)], grid[min(best + 2, grid.size - 1)]

    def refine(sel, lo_: float, hi_: float) -> tuple[float, float]:
        def f(log_s):
            r = residuals(math.exp(log_s))
            return cost_of(r if sel is None else r[sel], tau_fit)

        if sel is not None:  # a subset searches a wide window (its own grid) so that its spread is honest
            g = np.linspace(lo_, hi_, 41)
            j = int(np.argmin([f(x) for x in g]))
            lo_, hi_ = g[max(j - 1, 0)], g[min(j + 1, g.size - 1)]
        res = minimize_scalar(f, bounds=(lo_, hi_), method="bounded", options={"xatol": 1e-6})
        return float(res.x), float(res.fun)

    log_s, c = refine(None, a, b)
    s = math.exp(log_s)
    r = residuals(s)
    landed = np.isfinite(r)
    if landed.mean() < 0.25:  # too little overlap between the views to say anything
        return ScaleEstimate(math.nan, math.nan, int(n_used), 0.0, math.nan, math.inf, False)
    # Standard error from K interleaved pixel subsets fitted separately (grouped jackknife-like):
    # std(log s_k) / sqrt(K). Honest for independent pixel errors, optimistic for correlated ones.
    k = 8
    if landed.sum() >= 20 * k and b > a:
        logs = [refine(np.arange(j, r.size, k), log_s - 0.5, log_s + 0.5)[0] for j in range(k)]
        std_log = float(np.std(logs, ddof=1) / math.sqrt(k))
    else:
        std_log = math.inf
    return ScaleEstimate(
        scale=s,
        cost=c,
        n_points=int(n_used),
        inlier_fraction=float(np.mean(np.abs(np.where(landed, r, np.inf)) < tau)),
        median_abs_residual=float(np.median(np.abs(r[landed]))) if landed.any() else math.nan,
        rel_std=std_log,
        well_determined=bool(std_log < max_rel_std and landed.mean() >= 0.25),
    )


def estimate_scale_from_sequence(depths_mm, world_from_camera, camera: CameraModel, mask=None, *, step: int = 1,
                                 min_baseline_mm: float = 0.5, **kwargs) -> tuple[float, list[ScaleEstimate]]:
    """One scale for a sequence: median of the well-determined pairwise estimates.

    Args:
        depths_mm: (N, H, W) predicted z-depth of N frames, mm (one unknown scale).
        world_from_camera: (N, 4, 4) EM-tracked camera poses, mm.
        camera: the camera.
        mask: optional (H, W) bool.
        step: frame gap of the pairs (i - step, i).
        min_baseline_mm: pairs with a smaller camera translation are skipped.
        **kwargs: passed to `estimate_scale_from_motion`.

    Returns:
        (scale or NaN if no pair is well determined, the per-pair estimates used).
    """
    depths = np.asarray(depths_mm, dtype=np.float64)
    poses = check_transform(world_from_camera, name="world_from_camera")
    if depths.ndim != 3 or poses.shape != (depths.shape[0], 4, 4):
        raise ShapeError(f"depths_mm, world_from_camera: expected (N, H, W) and (N, 4, 4), got {depths.shape} and {poses.shape}")
    estimates = []
    for i in range(step, depths.shape[0]):
        prev_from_curr = invert_transform(poses[i - step]) @ poses[i]
        if np.linalg.norm(prev_from_curr[:3, 3]) < min_baseline_mm:
            continue
        e = estimate_scale_from_motion(depths[i - step], depths[i], camera, prev_from_curr, mask, **kwargs)
        if e.well_determined:
            estimates.append(e)
    if not estimates:
        return math.nan, []
    return float(np.median([e.scale for e in estimates])), estimates


# -- temporal filter ---------------------------------------------------------------------------------------
class TemporalDepthFilter:
    """Motion-compensated exponential fusion of per-frame depth (see module doc).

    Args:
        camera: the camera of the depth maps.
        alpha: weight of the new frame at steady state, in (0, 1] (1: no filtering).
        max_rel_diff: largest |d_new - d_warp| / d_warp still fused; beyond, the new value is taken.
        refine: refinement steps of the warp (`warp_depth`; 1 here for speed). One filter step at 256 x 256
            took ~12 ms of CPU time on this project's shared 2-core machine (36 ms before the warp was
            vectorised; `bench/bench_live.py`).

    Call `filter(depth_mm, world_from_camera) -> depth_mm` once per frame, in time order; `reset()`
    forgets the past (e.g. after a tracking loss). `state` exposes (depth, weight, world_from_camera).
    """

    def __init__(self, camera: CameraModel, alpha: float = 0.2, max_rel_diff: float = 0.1, refine: int = 1):
        if not isinstance(camera, CameraModel):
            raise ValueError(f"camera: expected a CameraModel, got {type(camera).__name__}")
        if not 0.0 < float(alpha) <= 1.0:
            raise ValueError(f"alpha: expected 0 < alpha <= 1, got {alpha!r}")
        if not float(max_rel_diff) > 0.0:
            raise ValueError(f"max_rel_diff: expected > 0, got {max_rel_diff!r}")
        self.camera = camera
        self.alpha = float(alpha)
        self.max_rel_diff = float(max_rel_diff)
        self.refine = int(refine)
        self._rays = camera.pixel_rays()
        self.reset()

    def reset(self) -> None:
        """Forget the fused depth, weights and pose."""
        self._depth: np.ndarray | None = None
        self._weight: np.ndarray | None = None
        self._pose: np.ndarray | None = None

    @property
    def state(self) -> dict | None:
        """{"depth_mm", "weight", "world_from_camera"} copies, or None before the first frame."""
        if self._depth is None:
            return None
        return {"depth_mm": self._depth.astype(np.float32), "weight": self._weight.copy(), "world_from_camera": self._pose.copy()}

    def __call__(self, depth_mm, world_from_camera) -> np.ndarray:
        """Fuse one frame.

        Args:
            depth_mm: (H, W) metric z-depth of the current frame, mm; NaN invalid.
            world_from_camera: (4, 4) current camera pose in the tracker/world frame, mm.

        Returns:
            (H, W) float32 filtered z-depth, mm (NaN where the input is NaN).
        """
        d = _check_depth(depth_mm, self.camera, "depth_mm")
        pose = check_transform(world_from_camera, name="world_from_camera")
        with np.errstate(invalid="ignore"):
            new_valid = np.isfinite(d) & (d > 0)
        if self._depth is None:
            fused = np.where(new_valid, d, np.nan)
            weight = new_valid.astype(np.float64)
        else:
            curr_from_prev = invert_transform(pose) @ self._pose
            warped, source = _warp(self._depth, self.camera, curr_from_prev, self._rays, self.refine)
            w_warp = np.where(source >= 0, self._weight.ravel()[np.maximum(source, 0)], 0.0)
            with np.errstate(invalid="ignore"):
                agree = new_valid & np.isfinite(warped) & (np.abs(d - warped) <= self.max_rel_diff * warped) & (w_warp > 0)
            a = np.maximum(1.0 / (w_warp + 1.0), self.alpha)
            fused = np.where(agree, warped + a * (d - np.where(agree, warped, 0.0)), np.where(new_valid, d, np.nan))
            weight = np.where(agree, w_warp + 1.0, new_valid.astype(np.float64))
        self._depth, self._weight, self._pose = fused, weight, pose.copy()
        return fused.astype(np.float32)

    filter = __call__
