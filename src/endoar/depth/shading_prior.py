"""The shading prior: what brightness alone says about depth.

With the light at the camera (an endoscope's LEDs beside its lens) and a roughly uniform, Lambertian wall facing the
scope, the irradiance falls with the square of the distance, so the image brightness I ~ albedo * cos(theta) / d^2
and d ~ 1 / sqrt(I). `BrightnessDepth` is that one-line model as a depth path: grey level of the 3x3-blurred frame,
depth = `scale_mm / sqrt(max(I, floor))`. It is the baseline a learned path must beat on real frames (issue 12:
abs_rel 0.101 after per-image median scaling on the 35 real sinus frames, where a constant scores 0.110); its
absolute scale (`scale_mm`, the depth of a wall seen at full brightness) is a nominal value, so only scale-free
scores (median alignment) are meaningful for it.
"""

from __future__ import annotations

import time

import numpy as np

__all__ = ["BrightnessDepth", "brightness_depth"]


def brightness_depth(rgb: np.ndarray, scale_mm: float = 5.0, floor: float = 1e-3, blur_px: int = 3) -> np.ndarray:
    """(H, W) float32 depth, mm, from an (H, W, 3) uint8 RGB frame (module docstring); NaN where the frame is black
    (outside the field stop)."""
    import cv2

    grey = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
    if blur_px > 1:
        grey = cv2.blur(grey, (int(blur_px), int(blur_px)))
    depth = float(scale_mm) / np.sqrt(np.maximum(grey, float(floor)))
    depth[rgb.max(axis=2) == 0] = np.nan
    return depth.astype(np.float32)


class BrightnessDepth:
    """`brightness_depth` behind the estimator interface of `endoar.depth.infer.DepthEstimator` (path
    "brightness", backend "numpy")."""

    path = "brightness"
    backend = "numpy"

    def __init__(self, scale_mm: float = 5.0) -> None:
        self.scale_mm = float(scale_mm)

    def estimate(self, rgb: np.ndarray):
        return self.estimate_batch(np.asarray(rgb)[None])[0]

    def estimate_batch(self, rgbs) -> list:
        from endoar.depth.infer import DepthPrediction

        out = []
        for rgb in rgbs:
            t0 = time.perf_counter()
            d = brightness_depth(np.asarray(rgb), self.scale_mm)
            out.append(DepthPrediction(depth_mm=d, stages_ms={"depth": 1e3 * (time.perf_counter() - t0)},
                                       path=self.path, backend=self.backend))
        return out
