"""A planar chessboard seen through a camera's true lens: the calibration images a user would take.

For every pixel, a grid of `supersample x supersample` sub-pixel samples is back-projected through the
lens *with* its distortion (the ray that the lens bends onto that sample: `CameraModel.backproject`,
undistorting), intersected with the board plane (z = 0 in the pattern frame), and the board's
reflectance is looked up there; the samples are averaged (box-filter anti-aliasing), lit by the scope's
own light (inverse-square fall-off from the tip, Lambert's cosine, a radial vignette), auto-exposed,
blurred by a small Gaussian (optics) and given Gaussian sensor noise. Only pixels at a colour edge are
supersampled (the others are uniform within their footprint); the result equals full supersampling to a
grey level, at ~7 ms a 256 x 256 view instead of ~50 ms.

The board (pattern frame, mm, the frame of `calibration.camera.chessboard_object_points`):

- the inner corners (the detector's keypoints) are at `(i * square_mm, j * square_mm, 0)`,
  `i < cols`, `j < rows`, so the checker region spans `[-s, cols * s] x [-s, rows * s]` (`s = square_mm`)
  with `(cols + 1) x (rows + 1)` squares;
- square `(ix, iy) = (floor(x / s), floor(y / s))` is *black* when `ix + iy` is even: the square
  between the corners 0, 1, cols and cols + 1 (the pattern's origin square) is black. With `cols + rows`
  odd the square diagonally opposite it is white, so the colours fix the 180 deg ambiguity of a detected
  grid without any truth;
- a white paper margin `margin_squares` squares wide surrounds the checker region (the quiet zone
  OpenCV's detectors need); beyond it, and along rays that miss the plane, a dark background.
"""

from __future__ import annotations

import functools

import cv2
import numpy as np

from endoar.errors import ShapeError
from endoar.geometry.camera import CameraModel
from endoar.geometry.transforms import check_transform

__all__ = ["BLACK", "WHITE", "BACKGROUND", "subpixel_rays", "board_reflectance", "render_chessboard"]

#: Reflectances of the black squares, the white squares and paper, and the surroundings.
BLACK = 0.06
WHITE = 0.85
BACKGROUND = 0.12


@functools.lru_cache(maxsize=4)
def _subpixel_rays_cached(camera: CameraModel, supersample: int) -> np.ndarray:
    w, h = camera.image_size
    s = int(supersample)
    if s == 1:
        rays = camera.pixel_rays(distorted=True).reshape(h, w, 1, 3)
    else:
        off = (np.arange(s) + 0.5) / s - 0.5  # sub-pixel offsets from the pixel centre
        du, dv = np.meshgrid(off, off)
        uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        pix = np.stack([uu[:, :, None] + du.ravel(), vv[:, :, None] + dv.ravel()], axis=-1)  # (h, w, s*s, 2)
        rays = camera.backproject(pix.reshape(-1, 2), np.ones(h * w * s * s), undistort=True).reshape(h, w, s * s, 3)
    rays = np.ascontiguousarray(rays)
    rays.setflags(write=False)
    return rays


@functools.lru_cache(maxsize=4)
def _unit_rays_cached(camera: CameraModel, supersample: int) -> tuple[np.ndarray, np.ndarray]:
    """float32 rays (h, w, S, 3) at z = 1 and their lengths (h, w, S): the per-view arithmetic's input.

    float32: the board point of a ray is found to ~1e-6 mm at these ranges."""
    rays = _subpixel_rays_cached(camera, supersample)
    r32 = rays.astype(np.float32)
    norm = np.sqrt(np.sum(rays**2, axis=-1)).astype(np.float32)
    for a in (r32, norm):
        a.setflags(write=False)
    return r32, norm


def subpixel_rays(camera: CameraModel, supersample: int = 4) -> np.ndarray:
    """Rays through a `supersample x supersample` grid in every pixel, through the lens (distortion removed).

    Args:
        camera: the (true) camera; pixel centres at integer coordinates.
        supersample: samples per pixel side (>= 1; 1: the pixel centres, `pixel_rays(distorted=True)`).

    Returns:
        (h, w, supersample**2, 3) float64, camera frame, scaled to z = 1; NaN where the distortion is not
        invertible. Read-only and cached per (camera, supersample): a calibration renders many views.
    """
    s = int(supersample)
    if s != supersample or s < 1:
        raise ValueError(f"supersample: expected an integer >= 1, got {supersample!r}")
    return _subpixel_rays_cached(camera, s)


def board_reflectance(x_mm, y_mm, *, corners=(9, 6), square_mm: float = 1.5, margin_squares: float = 1.0) -> np.ndarray:
    """Reflectance of the board at pattern-frame points (module docstring for the layout).

    Args:
        x_mm, y_mm: (...) pattern-frame coordinates on the plane z = 0, mm (NaN: background).
        corners: (cols, rows) inner corners.
        square_mm: square side, mm.
        margin_squares: width of the white margin around the checker region, squares.

    Returns:
        (...) reflectance in [0, 1] (`BLACK`, `WHITE` or `BACKGROUND`), float32 for float32 input, else float64.
    """
    cols, rows = (int(c) for c in corners)
    s = float(square_mm)
    x, y = np.asarray(x_mm), np.asarray(y_mm)
    if not (np.issubdtype(x.dtype, np.floating) and np.issubdtype(y.dtype, np.floating)):
        x, y = x.astype(np.float64), y.astype(np.float64)
    with np.errstate(invalid="ignore"):
        u = x * x.dtype.type(1.0 / s) + x.dtype.type(1.0)  # square index + 1: the checker is 0 <= u < cols + 1
        v = y * y.dtype.type(1.0 / s) + y.dtype.type(1.0)
        m = float(margin_squares)
        paper = (u >= -m) & (u <= cols + 1 + m) & (v >= -m) & (v <= rows + 1 + m)  # NaN: False
        checker = (u >= 0) & (u < cols + 1) & (v >= 0) & (v < rows + 1)
        # truncation is floor where u, v >= 0 (the checker); elsewhere (NaN included) the parity is unused
        parity = (np.where(checker, u, 0).astype(np.int32) + np.where(checker, v, 0).astype(np.int32)) & 1
    black = checker & (parity == 0)  # (ix + iy) even, ix = floor(u) - 1, iy = floor(v) - 1
    out = np.where(paper, x.dtype.type(WHITE), x.dtype.type(BACKGROUND))
    out[black] = BLACK
    return out


def render_chessboard(camera: CameraModel, camera_from_pattern, *, corners=(9, 6), square_mm: float = 1.5,
                      supersample: int = 4, blur_sigma_px: float = 0.5, noise_std: float = 2.0,
                      vignetting: float = 0.35, falloff: bool = True, exposure: float = 0.9,
                      margin_squares: float = 1.0, seed: int = 0) -> np.ndarray:
    """Render a chessboard view through the camera's lens, distortion included.

    Args:
        camera: the true lens (K, distortion, image size).
        camera_from_pattern: (4, 4) board pose in the camera frame, mm (the camera on the board's -z side).
        corners: (cols, rows) inner corners (`chessboard_object_points(cols, rows, square_mm)` are exactly
            the image's corners).
        square_mm: square side, mm.
        supersample: samples per pixel side (anti-aliasing; 1: pixel centres only).
        blur_sigma_px: std of the optics' Gaussian blur, px (0: none).
        noise_std: std of the Gaussian sensor noise, grey levels of 255 (0: none).
        vignetting: radial light fall-off of the optics: gain `1 - vignetting * (r / r_corner)^2`.
        falloff: light the board from the scope tip (irradiance `cos(incidence) / range^2`); False: uniform.
        exposure: auto-exposure target: the 99th percentile of the frame's radiance maps to
            `exposure * 255` grey levels.
        margin_squares: white margin around the checker region, squares.
        seed: seed of the sensor noise (the image is deterministic for a seed).

    Returns:
        (h, w) uint8 grey image, row v, column u (pixel centres at integer coordinates).

    Raises:
        ShapeError: `camera_from_pattern` is not a (4, 4) rigid transform.
        ValueError: `corners` with fewer than 2 per side, or a non-positive `square_mm`.
    """
    cfp = np.asarray(check_transform(camera_from_pattern, "camera_from_pattern"), dtype=np.float64)
    if cfp.shape != (4, 4):
        raise ShapeError(f"camera_from_pattern: expected one (4, 4) transform, got shape {cfp.shape}")
    cols, rows = (int(c) for c in corners)
    if cols < 2 or rows < 2:
        raise ValueError(f"corners: need at least 2 inner corners per side, got {corners!r}")
    if not square_mm > 0:
        raise ValueError(f"square_mm: expected > 0, got {square_mm!r}")
    w, h = camera.image_size
    subpixel_rays(camera, supersample)  # validates `supersample`
    r_mat, t_vec = cfp[:3, :3], cfp[:3, 3]
    # The plane's homography: a board point (X, Y, 0) is at p = [r0 r1 t] (X, Y, 1)^T in the camera, so the
    # ray p = lam * d meets the board at (X, Y, 1) = lam * H d with H = [r0 r1 t]^-1, and lam = 1 / (H d)_z
    # (> 0: in front of the camera).
    g = np.column_stack([r_mat[:, 0], r_mat[:, 1], t_vec])
    if abs(np.linalg.det(g)) < 1e-12:
        return _finish(np.full((h, w), BACKGROUND), camera, blur_sigma_px, noise_std, vignetting, exposure, seed)
    h_inv_t = np.linalg.inv(g).T.astype(np.float32)
    # irradiance from the tip: cos(incidence) / range^2 = |n . t| ((H d)_z / |d|)^3, taken relative to the
    # board's centre (1 / |p_centre|^3): the board's middle is lit at 1, the far surroundings are left at 1
    centre = r_mat @ np.array([0.5 * (cols - 1) * square_mm, 0.5 * (rows - 1) * square_mm, 0.0]) + t_vec
    light_scale = np.float32(np.linalg.norm(centre))

    def shade(d: np.ndarray, d_len: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(reflectance, reflectance x light) along rays d (..., 3) of lengths d_len (...)."""
        q = d @ h_inv_t
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            inv_lam = q[..., 2]
            hit = inv_lam > 0  # NaN rays (beyond the lens's invertible region) compare False
            x_pat = np.where(hit, q[..., 0] / inv_lam, np.float32(np.nan))
            y_pat = np.where(hit, q[..., 1] / inv_lam, np.float32(np.nan))
            refl = board_reflectance(x_pat, y_pat, corners=(cols, rows), square_mm=square_mm,
                                     margin_squares=margin_squares)
            if not falloff:
                return refl, refl
            light = np.where(hit & (refl != BACKGROUND), (light_scale * inv_lam / d_len) ** 3, np.float32(1.0))
        return refl, refl * light

    # Pixel centres first; then the pixels whose 3 x 3 neighbourhood changes colour (the only ones a colour
    # edge can cross: a straight edge within 0.71 px of a centre has a neighbouring centre beyond it) are
    # supersampled. Elsewhere the box filter of a smooth light times a constant reflectance is its centre
    # value to second order.
    c_rays, c_len = _unit_rays_cached(camera, 1)
    refl_c, radiance = shade(c_rays[:, :, 0], c_len[:, :, 0])  # (h, w)
    if int(supersample) > 1:
        kernel = np.ones((3, 3), np.uint8)
        edge = cv2.dilate(refl_c, kernel) != cv2.erode(refl_c, kernel)
        if np.any(edge):
            rays, ray_len = _unit_rays_cached(camera, int(supersample))  # (h, w, S, 3) at z = 1, (h, w, S)
            radiance[edge] = np.mean(shade(rays[edge], ray_len[edge])[1], axis=-1)
    return _finish(radiance, camera, blur_sigma_px, noise_std, vignetting, exposure, seed)


def _finish(radiance: np.ndarray, camera: CameraModel, blur_sigma_px: float, noise_std: float, vignetting: float,
            exposure: float, seed: int) -> np.ndarray:
    """Vignette, auto-expose, blur, add sensor noise and quantise a (h, w) radiance image to uint8."""
    h, w = radiance.shape
    if vignetting:
        uu, vv = np.meshgrid(np.arange(w) - camera.cx, np.arange(h) - camera.cy)
        r_corner2 = max(camera.cx, w - 1 - camera.cx) ** 2 + max(camera.cy, h - 1 - camera.cy) ** 2
        radiance = radiance * np.clip(1.0 - float(vignetting) * (uu**2 + vv**2) / r_corner2, 0.0, None)
    top = float(np.percentile(radiance, 99.0))
    img = radiance * (float(exposure) * 255.0 / top if top > 0 else 255.0)
    if blur_sigma_px > 0:
        img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), float(blur_sigma_px), borderType=cv2.BORDER_REFLECT)
    if noise_std > 0:
        img = img + np.random.default_rng(seed).normal(0.0, float(noise_std), img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)
