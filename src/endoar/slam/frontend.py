"""Visual front end of the odometry: KLT tracking of Shi-Tomasi corners, ORB for relocalisation.

Tracks live in the *working image* (the input downscaled to at most `VOConfig.max_width` px wide).
Every track has an integer id; a track that is triangulated becomes the map point with the same id.

* `highpass` -- the grey image minus its Gaussian blur: KLT assumes brightness constancy, and smooth
  additive light that moves over the texture (a glaring LED's bloom, the tip LEDs' fall-off) would
  otherwise drag the windows with it.
* `valid_region` -- where features may live: bright enough (not the black field stop around an
  endoscope's circular image, not a black frame) and away from the border, optionally ANDed with a
  caller's mask.
* `FeatureTracker.track` -- pyramidal Lucas-Kanade flow (`cv2.calcOpticalFlowPyrLK`) forward and
  backward; a track survives when both directions converge, the round trip returns within
  `fb_max_px` and the new position lies in the valid region.
* `FeatureTracker.detect` -- `cv2.goodFeaturesToTrack` (Shi-Tomasi) outside discs around the tracks
  that exist, to top the count back up.
"""

from __future__ import annotations

import logging
import math

import cv2
import numpy as np

__all__ = ["to_gray", "highpass", "valid_region", "FeatureTracker", "orb_keypoints"]

logger = logging.getLogger(__name__)


def to_gray(image) -> np.ndarray:
    """8-bit grey image from (H, W) or (H, W, 3|4) BGR(A), uint8 / uint16 / float in [0, 1].

    Raises:
        ValueError: not an image array.
    """
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] in (3, 4):
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    elif img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    if img.ndim != 2 or img.size == 0:
        raise ValueError(f"image: expected (H, W) or (H, W, 3) array, got shape {np.asarray(image).shape}")
    if img.dtype == np.uint8:
        return np.ascontiguousarray(img)
    if img.dtype == np.uint16:
        return (img >> 8).astype(np.uint8)
    if np.issubdtype(img.dtype, np.floating):
        return np.clip(np.nan_to_num(img) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return np.clip(img, 0, 255).astype(np.uint8)


def box_width_for_sigma(sigma_px: float, passes: int = 3) -> int:
    """Odd box width whose `passes`-fold repetition has about the standard deviation `sigma_px` (a box of width w
    has variance (w^2 - 1) / 12; n passes add up)."""
    w = int(round(math.sqrt(12.0 * float(sigma_px) ** 2 / passes + 1.0)))
    return max(1, w + (w % 2 == 0))


def highpass(gray: np.ndarray, sigma_px: float) -> np.ndarray:
    """(H, W) uint8 grey minus its low-pass of `sigma_px`, re-centred at 128 (saturating): structure finer than
    ~sigma stays, smooth additive light leaves. The low-pass is three full-size box blurs (a Gaussian to within a
    few percent, central limit; width `box_width_for_sigma`): ~0.3 ms at 256 x 256 for sigma 16 where
    `cv2.GaussianBlur` takes ~7 ms. (A Gaussian at half or quarter size, upsampled, let the glare twin's VO drift
    to ~4 mm and is not used.)"""
    w = box_width_for_sigma(sigma_px)
    blur = cv2.blur(gray, (w, w))
    blur = cv2.blur(blur, (w, w))
    blur = cv2.blur(blur, (w, w))
    return cv2.addWeighted(gray, 1.0, blur, -1.0, 128.0)


def valid_region(gray: np.ndarray, dark_threshold: int, border_px: int, mask: np.ndarray | None = None,
                 bright_threshold: int = 255) -> np.ndarray:
    """uint8 mask (255 = features allowed): brighter than `dark_threshold` and darker than
    `bright_threshold` (saturated specular highlights move with the light, not the tissue), >= `border_px`
    from the image border and from any such pixel (so the rim of a field stop yields no corners), inside
    `mask`."""
    valid = ((gray > dark_threshold) & (gray < bright_threshold)).astype(np.uint8) * 255
    if mask is not None:
        valid &= mask
    if border_px > 0:
        valid[:border_px] = 0
        valid[-border_px:] = 0
        valid[:, :border_px] = 0
        valid[:, -border_px:] = 0
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * border_px + 1, 2 * border_px + 1))
        valid = cv2.erode(valid, kernel)
    return valid


class FeatureTracker:
    """KLT + Shi-Tomasi with a forward-backward check; stateless apart from its parameters."""

    def __init__(self, win_px: int = 21, levels: int = 3, fb_max_px: float = 1.0, quality: float = 0.01,
                 min_distance_px: float = 8.0, block_size: int = 5):
        self.win = (int(win_px), int(win_px))
        self.levels = int(levels)
        self.fb_max_px = float(fb_max_px)
        self.quality = float(quality)
        self.min_distance_px = float(min_distance_px)
        self.block_size = int(block_size)
        self._criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 0.03)

    def track(self, prev_gray, gray, uv: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Track (N, 2) px positions from the previous image into this one.

        Returns:
            (uv_new (N, 2) float32 px, ok (N,) bool).
        """
        n = len(uv)
        if n == 0:
            return np.zeros((0, 2), np.float32), np.zeros(0, bool)
        p0 = np.ascontiguousarray(uv, dtype=np.float32).reshape(-1, 1, 2)
        flags = 0
        p1, st, _ = cv2.calcOpticalFlowPyrLK(prev_gray, gray, p0, None, winSize=self.win, maxLevel=self.levels,
                                             criteria=self._criteria, flags=flags, minEigThreshold=1e-3)
        ok = st.ravel() == 1
        if np.any(ok):
            p0b, st_b, _ = cv2.calcOpticalFlowPyrLK(gray, prev_gray, p1, None, winSize=self.win, maxLevel=self.levels,
                                                    criteria=self._criteria, flags=flags, minEigThreshold=1e-3)
            fb = np.linalg.norm((p0b - p0).reshape(-1, 2), axis=1)
            ok &= (st_b.ravel() == 1) & (fb < self.fb_max_px)
        p1 = p1.reshape(-1, 2)
        h, w = valid.shape
        ui = np.round(p1[:, 0]).astype(np.int64)
        vi = np.round(p1[:, 1]).astype(np.int64)
        inside = (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h) & np.isfinite(p1).all(axis=1)
        ok &= inside
        ok[ok] = valid[vi[ok], ui[ok]] > 0
        return p1, ok

    def detect(self, gray: np.ndarray, valid: np.ndarray, existing_uv: np.ndarray, n_max: int) -> np.ndarray:
        """Up to `n_max` new Shi-Tomasi corners, at least `min_distance_px` from each other and from
        `existing_uv` (M, 2). Returns (K, 2) float32 px."""
        if n_max <= 0:
            return np.zeros((0, 2), np.float32)
        mask = valid
        if len(existing_uv):
            mask = valid.copy()
            r = max(1, int(round(self.min_distance_px)))
            for u, v in np.round(existing_uv).astype(np.int32):
                cv2.circle(mask, (int(u), int(v)), r, 0, -1)
        if not mask.any():
            return np.zeros((0, 2), np.float32)
        pts = cv2.goodFeaturesToTrack(gray, maxCorners=int(n_max), qualityLevel=self.quality,
                                      minDistance=self.min_distance_px, mask=mask, blockSize=self.block_size)
        if pts is None:
            return np.zeros((0, 2), np.float32)
        return pts.reshape(-1, 2).astype(np.float32)


def orb_keypoints(gray: np.ndarray, uv: np.ndarray, patch_size: int = 15) -> list:
    """cv2.KeyPoints at `uv` (N, 2) px with ORB's intensity-centroid orientation (Rublee et al. 2011).

    `cv2.ORB.compute` on caller-given keypoints keeps their angle, so without this the descriptors of
    tracked corners would be unrotated while those `detectAndCompute` finds are oriented. `class_id` is
    the row in `uv`; points closer than the patch radius to the border get angle 0.
    """
    r = patch_size // 2
    h, w = gray.shape
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    disc = (xx**2 + yy**2) <= r * r
    ui = np.round(uv[:, 0]).astype(np.int64)
    vi = np.round(uv[:, 1]).astype(np.int64)
    inside = (ui >= r) & (ui < w - r) & (vi >= r) & (vi < h - r)
    angles = np.zeros(len(uv))
    if inside.any():
        rows = vi[inside, None, None] + yy[None]
        cols = ui[inside, None, None] + xx[None]
        patch = gray[rows, cols].astype(np.float64) * disc
        m10 = np.sum(patch * xx, axis=(1, 2))
        m01 = np.sum(patch * yy, axis=(1, 2))
        angles[inside] = np.degrees(np.arctan2(m01, m10)) % 360.0
    return [cv2.KeyPoint(float(u), float(v), float(patch_size), float(a), 0, 0, int(k))
            for k, ((u, v), a) in enumerate(zip(uv, angles))]
