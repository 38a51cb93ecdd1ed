"""6-D image stitching (thesis section 3.3.2, Figs. 3.6c / 3.9): frames projected onto the scene plane by their
camera poses, blended into one mosaic; scored against the mosaic from true poses.

The mosaic is an orthographic map of the plane z = plane_z_mm (world frame) at `mm_per_px`: mosaic pixel (col, row)
is the world point (x0 + col * mm_per_px, y0 + row * mm_per_px, plane_z_mm). Each frame is sampled at the projection
of every mosaic point it sees (cv2.remap, distortion included) and blended with a feathering weight that falls to 0
at the image border. Off-plane structure (block tops) smears, as in the thesis.

`landmark_error_px` is exact, needing no feature matching: a plane landmark seen in frame k at its true pixel u_k is
placed by an estimated pose at the intersection of u_k's ray with the plane; the distance to the landmark's true
position, in mosaic pixels, averaged over the frames that see it.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from endoar.errors import ShapeError
from endoar.geometry.camera import CameraModel
from endoar.geometry.transforms import check_transform, invert_transform

__all__ = ["PlaneMosaic", "MosaicGrid", "landmark_error_px"]


@dataclass(frozen=True)
class MosaicGrid:
    """The plane and its sampling: x0_mm, y0_mm (corner), mm_per_px, width_px, height_px, plane_z_mm."""

    x0_mm: float
    y0_mm: float
    mm_per_px: float
    width_px: int
    height_px: int
    plane_z_mm: float

    @classmethod
    def around(cls, centre_xy_mm, half_size_mm: float, mm_per_px: float, plane_z_mm: float) -> "MosaicGrid":
        n = int(round(2 * half_size_mm / mm_per_px))
        return cls(float(centre_xy_mm[0] - half_size_mm), float(centre_xy_mm[1] - half_size_mm), float(mm_per_px), n, n,
                   float(plane_z_mm))

    def points_world(self) -> np.ndarray:
        """(H, W, 3) world points of the mosaic pixels."""
        cols, rows = np.meshgrid(np.arange(self.width_px), np.arange(self.height_px))
        return np.stack([self.x0_mm + cols * self.mm_per_px, self.y0_mm + rows * self.mm_per_px,
                         np.full(cols.shape, self.plane_z_mm)], axis=-1)

    def to_px(self, xy_mm) -> np.ndarray:
        xy = np.asarray(xy_mm, dtype=np.float64)
        return np.stack([(xy[..., 0] - self.x0_mm) / self.mm_per_px, (xy[..., 1] - self.y0_mm) / self.mm_per_px], axis=-1)


class PlaneMosaic:
    """Accumulates frames into a mosaic of the plane (weighted mean of the frames' colours)."""

    def __init__(self, grid: MosaicGrid, camera: CameraModel, feather: float = 0.15) -> None:
        self.grid = grid
        self.camera = camera
        self.feather = feather
        self._points = grid.points_world().reshape(-1, 3)
        self._sum = np.zeros((grid.height_px, grid.width_px, 3))
        self._weight = np.zeros((grid.height_px, grid.width_px))
        w, h = camera.width, camera.height
        u, v = np.meshgrid(np.arange(w), np.arange(h))
        edge = np.minimum.reduce([u, v, w - 1 - u, h - 1 - v]).astype(np.float64)
        self._feather_img = np.clip(edge / max(1.0, feather * min(w, h)), 0.0, 1.0).astype(np.float32)
        self.n_frames = 0

    def add(self, image: np.ndarray, world_from_camera, valid: np.ndarray | None = None) -> None:
        """Blend one frame (h, w, 3) uint8 taken from `world_from_camera` (4, 4); `valid` (h, w) bool masks pixels
        that show the scene (False on an occluder)."""
        img = np.asarray(image)
        if img.shape[:2] != (self.camera.height, self.camera.width) or img.ndim != 3:
            raise ShapeError(f"image: expected ({self.camera.height}, {self.camera.width}, 3), got {img.shape}")
        pose = check_transform(world_from_camera, "world_from_camera")
        p_cam = (invert_transform(pose) @ np.c_[self._points, np.ones(len(self._points))].T).T[:, :3]
        in_front = p_cam[:, 2] > 1e-3
        uv = np.full((len(p_cam), 2), -1e6)
        uv[in_front] = self.camera.project(p_cam[in_front])
        map_x = uv[:, 0].reshape(self.grid.height_px, self.grid.width_px).astype(np.float32)
        map_y = uv[:, 1].reshape(self.grid.height_px, self.grid.width_px).astype(np.float32)
        colour = cv2.remap(img, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        weight_img = self._feather_img if valid is None else self._feather_img * np.asarray(valid, dtype=np.float32)
        weight = cv2.remap(weight_img, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        self._sum += colour.astype(np.float64) * weight[..., None]
        self._weight += weight
        self.n_frames += 1

    @property
    def coverage_mask(self) -> np.ndarray:
        return self._weight > 1e-6

    def image(self) -> np.ndarray:
        """(H, W, 3) uint8 mosaic (black where no frame saw the plane)."""
        out = np.zeros_like(self._sum)
        m = self.coverage_mask
        out[m] = self._sum[m] / self._weight[m, None]
        return np.clip(np.round(out), 0, 255).astype(np.uint8)


def landmark_error_px(grid: MosaicGrid, camera: CameraModel, landmarks_world, true_world_from_camera,
                      estimated_world_from_camera) -> float:
    """Mean displacement (mosaic px) of plane landmarks when placed by the estimated poses (see the module doc).

    Args:
        landmarks_world: (L, 3) points on the plane, mm.
        true_world_from_camera, estimated_world_from_camera: (M, 4, 4) poses of the same M frames.
    """
    lm = np.asarray(landmarks_world, dtype=np.float64)
    truth = np.asarray(true_world_from_camera, dtype=np.float64)
    est = np.asarray(estimated_world_from_camera, dtype=np.float64)
    if truth.shape != est.shape or truth.ndim != 3:
        raise ShapeError(f"estimated_world_from_camera: expected shape {truth.shape}, got {est.shape}")
    errors = []
    for t_pose, e_pose in zip(truth, est):
        if not np.all(np.isfinite(e_pose)):
            continue
        p_cam = (invert_transform(t_pose) @ np.c_[lm, np.ones(len(lm))].T).T[:, :3]
        front = p_cam[:, 2] > 1e-3
        if not front.any():
            continue
        uv = camera.project(p_cam[front])
        inside = (uv[:, 0] >= 0) & (uv[:, 0] <= camera.width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= camera.height - 1)
        if not inside.any():
            continue
        rays_cam = camera.backproject(uv[inside], np.ones(int(inside.sum())))  # z = 1 points on each pixel's ray
        origin = e_pose[:3, 3]
        dirs = rays_cam @ e_pose[:3, :3].T
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (grid.plane_z_mm - origin[2]) / dirs[:, 2]
        hit = origin + s[:, None] * dirs
        ok = s > 0
        errors.extend((np.linalg.norm(hit[ok, :2] - lm[front][inside][ok, :2], axis=1) / grid.mm_per_px).tolist())
    return float(np.mean(errors)) if errors else float("nan")
