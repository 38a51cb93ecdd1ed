"""Pinhole camera with Brown-Conrady lens distortion (thesis eqs. 2.1-2.7, OpenCV's model).

Conventions (docs/conventions.md): camera frame x right, y down, z forward (mm); pixel centres at
integer coordinates, so the image spans [-0.5, w - 0.5] x [-0.5, h - 0.5]; intrinsics `K` 3x3 without
skew; distortion `dist = (k1, k2, p1, p2, k3)` acting on normalized coordinates (x, y) = (X/Z, Y/Z):

    r^2 = x^2 + y^2
    x' = x (1 + k1 r^2 + k2 r^4 + k3 r^6) + 2 p1 x y + p2 (r^2 + 2 x^2)      (eqs. 2.3, 2.5)
    y' = y (1 + k1 r^2 + k2 r^4 + k3 r^6) + p1 (r^2 + 2 y^2) + 2 p2 x y      (eqs. 2.4, 2.6)
    u = fx x' + cx,  v = fy y' + cy                                          (eq. 2.2)

exactly as `cv2.projectPoints`. Back-projection (eq. 2.7) inverts the distortion by Newton's method
and scales the ray (x, y, 1) by the z-depth.

>>> cam = CameraModel.from_fov(90.0, image_size=(257, 257))
>>> cam.project([[0.0, 0.0, 10.0], [10.0, 0.0, 10.0]]).round(3).tolist()
[[128.0, 128.0], [256.5, 128.0]]
>>> cam.backproject([[256.5, 128.0]], [10.0]).round(9).tolist()
[[10.0, 0.0, 10.0]]
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from endoar.checks import check_shape
from endoar.errors import DataError, ShapeError

__all__ = ["CameraModel"]

logger = logging.getLogger(__name__)

_NEWTON_MAX_ITER = 50
_NEWTON_TOL = 1e-14  # normalized units; ~1e-11 px for fx ~ 1000


def _dist5(values, name: str) -> np.ndarray:
    """Coerce an OpenCV distortion vector (4, 5, 8, 12 or 14 entries) to (k1, k2, p1, p2, k3)."""
    d = np.asarray(values, dtype=np.float64).ravel()
    if d.size == 4:
        d = np.append(d, 0.0)
    elif d.size > 5 and np.all(d[5:] == 0.0):
        d = d[:5]
    if d.size != 5:
        raise DataError(
            f"{name}: expected 4 or 5 distortion coefficients (k1 k2 p1 p2 [k3]), "
            f"or extra rational/prism terms all zero; got {d.size}: {d.tolist()}"
        )
    return d


@dataclass(frozen=True, eq=False)
class CameraModel:
    """Intrinsics and lens distortion of one camera at one resolution.

    Attributes:
        K: (3, 3) float64 intrinsic matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], px. Read-only.
        dist: (5,) float64 distortion (k1, k2, p1, p2, k3), dimensionless. Read-only.
        image_size: (width, height) in px.

    Raises (on construction):
        ShapeError: `K` not (3, 3) / `dist` not (5,) or non-finite values.
        ValueError: fx or fy not positive, `K` not of the skew-free pinhole form, bad `image_size`.
    """

    K: np.ndarray
    dist: np.ndarray = (0.0, 0.0, 0.0, 0.0, 0.0)
    image_size: tuple[int, int] = (256, 256)

    def __post_init__(self):
        K = check_shape(self.K, "3 3", name="K").copy()
        dist = check_shape(self.dist, "5", name="dist").copy()
        if not (K[0, 0] > 0 and K[1, 1] > 0):
            raise ValueError(f"K: focal lengths fx, fy must be > 0, got fx={K[0, 0]}, fy={K[1, 1]}")
        zeros = np.array([K[0, 1], K[1, 0], K[2, 0], K[2, 1]])
        if np.any(np.abs(zeros) > 1e-12 * K[0, 0]) or K[2, 2] != 1.0:
            raise ValueError(
                "K: expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew), got " + str(K.tolist())
            )
        K[0, 1] = K[1, 0] = K[2, 0] = K[2, 1] = 0.0
        K, dist = K + 0.0, dist + 0.0  # no -0.0, so equal cameras hash alike
        try:
            size = () if isinstance(self.image_size, str) else tuple(float(s) for s in self.image_size)
        except (TypeError, ValueError):
            size = ()
        if len(size) != 2 or not all(np.isfinite(s) and s == int(s) and s > 0 for s in size):
            raise ValueError(f"image_size: expected (width, height) positive integers, got {self.image_size!r}")
        K.setflags(write=False)
        dist.setflags(write=False)
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", dist)
        object.__setattr__(self, "image_size", (int(size[0]), int(size[1])))
        object.__setattr__(self, "_cache", {})

    # -- identity ---------------------------------------------------------------------------------
    def __eq__(self, other) -> bool:
        if not isinstance(other, CameraModel):
            return NotImplemented
        return (
            self.image_size == other.image_size
            and np.array_equal(self.K, other.K)
            and np.array_equal(self.dist, other.dist)
        )

    def __hash__(self) -> int:
        return hash((self.K.tobytes(), self.dist.tobytes(), self.image_size))

    def __getstate__(self):
        return {"K": self.K, "dist": self.dist, "image_size": self.image_size}

    def __setstate__(self, state):
        self.__init__(**state)

    # -- properties -------------------------------------------------------------------------------
    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def width(self) -> int:
        return self.image_size[0]

    @property
    def height(self) -> int:
        return self.image_size[1]

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist != 0.0))

    @property
    def fov_deg(self) -> tuple[float, float]:
        """(horizontal, vertical) field of view of the ideal pinhole (pixel edges), degrees."""
        w, h = self.image_size
        hx = np.arctan((self.cx + 0.5) / self.fx) + np.arctan((w - 0.5 - self.cx) / self.fx)
        hy = np.arctan((self.cy + 0.5) / self.fy) + np.arctan((h - 0.5 - self.cy) / self.fy)
        return float(np.degrees(hx)), float(np.degrees(hy))

    # -- distortion in normalized coordinates -----------------------------------------------------
    def distort_normalized(self, xy) -> np.ndarray:
        """Apply lens distortion (eqs. 2.3-2.6) to normalized coordinates.

        Args:
            xy: (..., 2) ideal normalized coordinates (X/Z, Y/Z). NaN propagates.

        Returns:
            (..., 2) distorted normalized coordinates.
        """
        xy = check_shape(xy, "... 2", name="xy", finite=False)
        return self._distort(xy)

    def _distort(self, xy: np.ndarray) -> np.ndarray:
        xd, yd = self._distort_xy(xy[..., 0], xy[..., 1])
        return np.stack([xd, yd], axis=-1)

    def _distort_xy(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k1, k2, p1, p2, k3 = self.dist
        xx, yy, xy = x * x, y * y, x * y
        r2 = xx + yy
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2.0 * p1 * xy + p2 * (r2 + 2.0 * xx)
        yd = y * radial + p1 * (r2 + 2.0 * yy) + 2.0 * p2 * xy
        return xd, yd

    def _distort_jacobian(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, ...]:
        """d(xd, yd)/d(x, y) as (a, b, c, d) = (dxd/dx, dxd/dy, dyd/dx, dyd/dy), and the radial factor."""
        k1, k2, p1, p2, k3 = self.dist
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        c2 = 2.0 * (k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2))  # 2 d(radial)/d(r2)
        a = radial + c2 * x * x + 2.0 * p1 * y + 6.0 * p2 * x
        b = c2 * x * y + 2.0 * p1 * x + 2.0 * p2 * y
        d = radial + c2 * y * y + 6.0 * p1 * y + 2.0 * p2 * x
        return a, b, b, d, radial

    def undistort_normalized(self, xy_distorted) -> np.ndarray:
        """Invert the lens distortion by damped Newton iteration.

        Args:
            xy_distorted: (..., 2) distorted normalized coordinates.

        Returns:
            (..., 2) ideal normalized coordinates; NaN where the iteration did not converge or the
            solution lies beyond the fold of the distortion polynomial (outside the region where it
            is invertible, e.g. the image corners of an over-fitted k3).
        """
        xyd = check_shape(xy_distorted, "... 2", name="xy_distorted", finite=False)
        return self._undistort(xyd)

    def _undistort(self, xyd: np.ndarray) -> np.ndarray:
        if not self.has_distortion:
            return xyd.copy()
        shape = xyd.shape
        tx = np.ascontiguousarray(xyd[..., 0]).ravel()
        ty = np.ascontiguousarray(xyd[..., 1]).ravel()
        x, y = tx.copy(), ty.copy()
        xd, yd = self._distort_xy(x, y)
        err = np.hypot(xd - tx, yd - ty)
        active = err > _NEWTON_TOL  # NaN compares False: NaN input stays NaN
        for _ in range(_NEWTON_MAX_ITER):
            n_active = int(np.count_nonzero(active))
            if n_active == 0:
                break
            # Work on the whole array while most points iterate (no gather cost), else on the rest.
            sub = slice(None) if n_active > 0.5 * x.size else np.flatnonzero(active)
            px, py, gx, gy, e0 = x[sub], y[sub], tx[sub], ty[sub], err[sub]
            rx, ry = self._distort_xy(px, py)
            rx -= gx
            ry -= gy
            a, b, c, d, _ = self._distort_jacobian(px, py)
            det = a * d - b * c
            det[np.abs(det) < 1e-300] = 1e-300
            sx = (d * rx - b * ry) / det
            sy = (a * ry - c * rx) / det
            cx, cy = px - sx, py - sy
            qx, qy = self._distort_xy(cx, cy)
            ec = np.hypot(qx - gx, qy - gy)
            # Backtracking where the full Newton step does not reduce the residual (rare).
            worse = np.flatnonzero(~(ec < e0) & ~(ec <= _NEWTON_TOL))
            scale = 1.0
            for _ in range(10):
                if worse.size == 0:
                    break
                scale *= 0.5
                wx, wy = px[worse] - scale * sx[worse], py[worse] - scale * sy[worse]
                qx, qy = self._distort_xy(wx, wy)
                ew = np.hypot(qx - gx[worse], qy - gy[worse])
                cx[worse], cy[worse], ec[worse] = wx, wy, ew
                worse = worse[~(ew < e0[worse]) & ~(ew <= _NEWTON_TOL)]
            better = (ec < e0) | (ec <= _NEWTON_TOL)
            x[sub] = np.where(better, cx, px)
            y[sub] = np.where(better, cy, py)
            err[sub] = np.where(better, ec, e0)
            # Converged, or stuck (no step reduces the residual any more: round-off level).
            done = ~better | (ec <= _NEWTON_TOL)
            if isinstance(sub, slice):
                active &= ~done
            else:
                active[sub[done]] = False
        # Accept residuals at round-off (~1e-12, well under 1e-9 px). Only the fold-free branch around
        # the optical axis is physical: the radial factor and the Jacobian determinant must stay
        # positive (beyond the fold a ray would come from the far side of the axis).
        a, b, c, d, radial = self._distort_jacobian(x, y)
        good = (err <= 1e-12 * np.maximum(1.0, np.hypot(tx, ty))) & (radial > 0) & (a * d - b * c > 0)
        if not np.all(good | ~np.isfinite(tx + ty)):
            logger.debug("undistort: %d points outside the invertible region, set to NaN", int(np.sum(~good)))
        out = np.stack([np.where(good, x, np.nan), np.where(good, y, np.nan)], axis=-1)
        return out.reshape(shape)

    # -- pixels <-> normalized --------------------------------------------------------------------
    def _to_pixels(self, xy: np.ndarray) -> np.ndarray:
        return np.stack([self.fx * xy[..., 0] + self.cx, self.fy * xy[..., 1] + self.cy], axis=-1)

    def _from_pixels(self, uv: np.ndarray) -> np.ndarray:
        return np.stack([(uv[..., 0] - self.cx) / self.fx, (uv[..., 1] - self.cy) / self.fy], axis=-1)

    def undistort_points(self, pixels) -> np.ndarray:
        """Map observed (distorted) pixels to ideal-pinhole pixels with the same `K`.

        Args:
            pixels: (..., N, 2) distorted pixel coordinates, px.

        Returns:
            (..., N, 2) undistorted pixel coordinates, px (NaN where not invertible).
        """
        uv = check_shape(pixels, "... 2", name="pixels", finite=False)
        return self._to_pixels(self._undistort(self._from_pixels(uv)))

    def distort_points(self, pixels) -> np.ndarray:
        """Map ideal-pinhole pixels to observed (distorted) pixels; inverse of `undistort_points`.

        Args:
            pixels: (..., N, 2) undistorted pixel coordinates, px.

        Returns:
            (..., N, 2) distorted pixel coordinates, px.
        """
        uv = check_shape(pixels, "... 2", name="pixels", finite=False)
        return self._to_pixels(self._distort(self._from_pixels(uv)))

    # -- projection -------------------------------------------------------------------------------
    def project(self, points_camera, distort: bool = True) -> np.ndarray:
        """Project points in the camera frame to pixels (eqs. 2.2-2.6), as `cv2.projectPoints`.

        Args:
            points_camera: (..., N, 3) points in the camera frame, mm. NaN propagates.
            distort: apply lens distortion (False: ideal pinhole pixels).

        Returns:
            (..., N, 2) pixel coordinates, px; NaN for points with z <= 0.
        """
        p = check_shape(points_camera, "... 3", name="points_camera", finite=False)
        z = p[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            inv_z = np.where(z > 0, 1.0 / np.where(z > 0, z, 1.0), np.nan)
        xy = p[..., :2] * inv_z[..., None]
        if distort and self.has_distortion:
            xy = self._distort(xy)
        return self._to_pixels(xy)

    def backproject(self, pixels, depth_mm, undistort: bool = True) -> np.ndarray:
        """Back-project pixels at known z-depth into the camera frame (eq. 2.7).

        Args:
            pixels: (..., N, 2) pixel coordinates, px (distorted ones if `undistort`).
            depth_mm: (..., N) z-depth along the optical axis, mm (broadcast against pixels). NaN
                propagates (invalid depth).
            undistort: remove lens distortion first.

        Returns:
            (..., N, 3) points in the camera frame, mm, with z == depth_mm.
        """
        uv = check_shape(pixels, "... 2", name="pixels", finite=False)
        depth = np.asarray(depth_mm, dtype=np.float64)
        try:
            np.broadcast_shapes(depth.shape, uv.shape[:-1])
        except ValueError:
            raise ShapeError(
                f"depth_mm: shape {depth.shape} does not broadcast with pixels {uv.shape[:-1]} (..., N)"
            ) from None
        xy = self._from_pixels(uv)
        if undistort and self.has_distortion:
            xy = self._undistort(xy)
        rays = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)
        return rays * depth[..., None]

    def pixel_rays(self, distorted: bool = True) -> np.ndarray:
        """Ray through every pixel centre, scaled to z = 1 (camera frame).

        Args:
            distorted: the image is distorted by the lens, so remove distortion (False: ideal pinhole).

        Returns:
            (height, width, 3) float64, rays[v, u] = (x, y, 1) through pixel (u, v); NaN where the
            distortion cannot be inverted. A fresh copy of a cached array.
        """
        key = ("rays", bool(distorted) and self.has_distortion)
        if key not in self._cache:
            w, h = self.image_size
            uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
            xy = self._from_pixels(np.stack([uu, vv], axis=-1))
            if key[1]:
                xy = self._undistort(xy)
            rays = np.concatenate([xy, np.ones((h, w, 1))], axis=-1)
            rays.setflags(write=False)
            self._cache[key] = rays
        return self._cache[key].copy()

    # -- images -----------------------------------------------------------------------------------
    def undistort_image(self, image, interpolation: int | None = None) -> np.ndarray:
        """Remove lens distortion from an image, keeping `K` (cv2.initUndistortRectifyMap + remap).

        Args:
            image: (height, width[, channels]) image of this camera.
            interpolation: a cv2.INTER_* flag, default cv2.INTER_LINEAR.

        Returns:
            Image of the same shape and dtype, as seen by the ideal pinhole camera `K`; pixels
            with no source are 0.
        """
        import cv2  # lazy: the camera model itself is numpy only

        img = np.asarray(image)
        w, h = self.image_size
        if img.ndim not in (2, 3) or img.shape[:2] != (h, w):
            raise ShapeError(f"image: expected shape ({h}, {w}[, C]) for image_size {self.image_size}, got {img.shape}")
        if not self.has_distortion:
            return img.copy()
        if "undistort_maps" not in self._cache:
            self._cache["undistort_maps"] = cv2.initUndistortRectifyMap(
                self.K, self.dist, None, self.K, (w, h), cv2.CV_32FC1
            )
        map1, map2 = self._cache["undistort_maps"]
        interp = cv2.INTER_LINEAR if interpolation is None else interpolation
        return cv2.remap(img, map1, map2, interp, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    # -- construction -----------------------------------------------------------------------------
    @classmethod
    def from_fov(cls, fov_deg: float, image_size=(256, 256), dist=(0.0, 0.0, 0.0, 0.0, 0.0)) -> "CameraModel":
        """Square-pixel camera with a given horizontal field of view of its ideal pinhole.

        The principal point is the image centre ((w - 1) / 2, (h - 1) / 2); the fov spans the pixel
        edges: fx = fy = (w / 2) / tan(fov / 2).

        Args:
            fov_deg: horizontal field of view in (0, 180) degrees.
            image_size: (width, height), px.
            dist: (5,) distortion (k1, k2, p1, p2, k3).
        """
        fov = float(fov_deg)
        if not 0.0 < fov < 180.0:
            raise ValueError(f"fov_deg: expected a value in (0, 180), got {fov_deg}")
        w, h = (int(s) for s in image_size)
        f = (w / 2.0) / np.tan(np.radians(fov) / 2.0)
        K = np.array([[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]])
        return cls(K=K, dist=dist, image_size=(w, h))

    def scaled(self, image_size) -> "CameraModel":
        """The same lens imaged at another resolution (pixel-centre convention kept).

        u' = (u + 0.5) s_x - 0.5 with s_x = w' / w (likewise v); distortion is unchanged.
        """
        w2, h2 = (int(s) for s in image_size)
        if w2 <= 0 or h2 <= 0:
            raise ValueError(f"image_size: expected positive (width, height), got {image_size!r}")
        sx, sy = w2 / self.width, h2 / self.height
        K = np.array(
            [
                [self.fx * sx, 0.0, (self.cx + 0.5) * sx - 0.5],
                [0.0, self.fy * sy, (self.cy + 0.5) * sy - 0.5],
                [0.0, 0.0, 1.0],
            ]
        )
        return CameraModel(K=K, dist=self.dist, image_size=(w2, h2))

    # -- serialization ----------------------------------------------------------------------------
    def to_dict(self) -> dict:
        """JSON-ready {"K": 3x3 list, "dist": [k1, k2, p1, p2, k3], "image_size": [w, h]}."""
        return {"K": self.K.tolist(), "dist": self.dist.tolist(), "image_size": list(self.image_size)}

    @classmethod
    def from_dict(cls, data: dict, source: str = "dict") -> "CameraModel":
        """Inverse of `to_dict`.

        Raises:
            DataError: a key is missing or malformed (the message quotes `source` and the key).
        """
        if not isinstance(data, dict):
            raise DataError(
                f"{source}: expected a JSON object with keys K, dist, image_size, got {type(data).__name__}"
            )
        for key in ("K", "dist", "image_size"):
            if key not in data:
                raise DataError(f"{source}: missing key {key!r} (expected K, dist, image_size)")
        try:
            K = np.asarray(data["K"], dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise DataError(f"{source}: key 'K' is not a 3x3 number array: {exc}") from None
        if K.shape != (3, 3):
            raise DataError(f"{source}: key 'K' must be 3x3, got shape {K.shape}")
        try:
            dist = _dist5(np.asarray(data["dist"], dtype=np.float64), name=f"{source}: key 'dist'")
        except (TypeError, ValueError) as exc:
            if isinstance(exc, DataError):
                raise
            raise DataError(f"{source}: key 'dist' is not a number list: {exc}") from None
        size = data["image_size"]
        if not (isinstance(size, (list, tuple)) and len(size) == 2):
            raise DataError(f"{source}: key 'image_size' must be [width, height], got {size!r}")
        try:
            return cls(K=K, dist=dist, image_size=tuple(size))
        except (ValueError, TypeError) as exc:
            raise DataError(f"{source}: invalid camera: {exc}") from None

    def save_json(self, path) -> Path:
        """Write `to_dict()` as JSON to `path` (parent folders created). Returns the path."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_dict(), indent=2) + "\n")
        return path

    @classmethod
    def load_json(cls, path) -> "CameraModel":
        """Read a camera written by `save_json`.

        Raises:
            DataError: missing file, invalid JSON, missing or malformed keys (quoting path and key).
        """
        path = Path(path)
        if not path.is_file():
            raise DataError(f"camera file not found: {path}")
        try:
            data = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise DataError(f"{path}: not valid JSON: {exc}") from None
        return cls.from_dict(data, source=str(path))

    @classmethod
    def from_opencv_yaml(cls, path, image_size=None) -> "CameraModel":
        """Read an OpenCV FileStorage (YAML/XML/JSON) calibration.

        Keys: `camera_matrix` (or `K`), `distortion_coefficients` (or `D`, `dist_coeffs`),
        `image_width` and `image_height` (or pass `image_size`).

        Raises:
            DataError: missing file or keys, malformed matrices.
        """
        import cv2

        path = Path(path)
        if not path.is_file():
            raise DataError(f"OpenCV calibration file not found: {path}")
        try:
            fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        except cv2.error as exc:
            raise DataError(f"{path}: cannot be parsed by cv2.FileStorage: {exc}") from None
        if not fs.isOpened():
            raise DataError(f"{path}: cannot be opened by cv2.FileStorage")
        try:

            def first(*names):
                for name in names:
                    node = fs.getNode(name)
                    if not node.empty():
                        return name, node
                return None, None

            k_name, k_node = first("camera_matrix", "K", "cameraMatrix")
            if k_node is None:
                raise DataError(f"{path}: missing key 'camera_matrix' (or 'K')")
            K = k_node.mat()
            if K is None or np.asarray(K).shape != (3, 3):
                raise DataError(f"{path}: key {k_name!r} must be a 3x3 matrix")
            d_name, d_node = first("distortion_coefficients", "D", "dist_coeffs", "distCoeffs")
            if d_node is None:
                raise DataError(f"{path}: missing key 'distortion_coefficients' (or 'D')")
            dist = d_node.mat()
            if dist is None:
                raise DataError(f"{path}: key {d_name!r} must be a matrix of distortion coefficients")
            dist = _dist5(dist, name=f"{path}: key {d_name!r}")
            if image_size is None:
                w_node, h_node = fs.getNode("image_width"), fs.getNode("image_height")
                if w_node.empty() or h_node.empty():
                    raise DataError(f"{path}: missing keys 'image_width'/'image_height' (or pass image_size)")
                image_size = (int(w_node.real()), int(h_node.real()))
        finally:
            fs.release()
        try:
            return cls(K=np.asarray(K, dtype=np.float64), dist=dist, image_size=tuple(image_size))
        except ValueError as exc:
            raise DataError(f"{path}: invalid camera: {exc}") from None

    @classmethod
    def from_sksurgery_text(cls, intrinsics_path, distortion_path, image_size) -> "CameraModel":
        """Read scikit-surgery text files: a 3x3 intrinsics matrix and a 1x5 distortion row.

        Raises:
            DataError: missing or malformed files.
        """
        arrays = []
        for label, p in (("intrinsics", intrinsics_path), ("distortion", distortion_path)):
            p = Path(p)
            if not p.is_file():
                raise DataError(f"{label} file not found: {p}")
            try:
                arrays.append(np.loadtxt(p, dtype=np.float64, ndmin=2))
            except ValueError as exc:
                raise DataError(f"{p}: malformed {label} text: {exc}") from None
        K, dist = arrays
        if K.shape != (3, 3):
            raise DataError(f"{intrinsics_path}: expected a 3x3 matrix, got shape {K.shape}")
        dist = _dist5(dist, name=str(distortion_path))
        try:
            return cls(K=K, dist=dist, image_size=tuple(image_size))
        except ValueError as exc:
            raise DataError(f"{intrinsics_path}: invalid camera: {exc}") from None


# -- one pixel mapping between resolutions ------------------------------------------------------------
def rescale_pixels(pixels, from_size, to_size) -> np.ndarray:
    """Map pixel coordinates between two resolutions of the same image (pixel-centre convention).

    Pixel centres are at integer coordinates and an image of width w spans [-0.5, w - 0.5]
    (docs/conventions.md), so the edges map onto the edges:

        u' = (u + 0.5) w' / w - 0.5,   v' = (v + 0.5) h' / h - 0.5

    the mapping `CameraModel.scaled` applies to the intrinsics: for a point X,
    `rescale_pixels(cam.project(X), cam.image_size, size) == cam.scaled(size).project(X)` up to
    round-off (distortion acts on normalized coordinates, which the rescaling leaves unchanged).

    Args:
        pixels: (..., 2) pixel coordinates (u, v) in an image of `from_size`, px. NaN propagates.
        from_size: (width, height) of the image the pixels are in, px.
        to_size: (width, height) of the image to map them into, px.

    Returns:
        (..., 2) float64 pixel coordinates in the image of `to_size`, px.

    Raises:
        ShapeError: `pixels` not (..., 2). ValueError: a size that is not two positive numbers.

    >>> rescale_pixels([[0.0, 0.0], [511.0, 255.5]], (512, 512), (256, 256)).tolist()
    [[-0.25, -0.25], [255.25, 127.5]]
    """
    uv = check_shape(pixels, "... 2", name="pixels", finite=False)
    sizes = []
    for name, size in (("from_size", from_size), ("to_size", to_size)):
        try:
            s = np.asarray(size, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            s = np.zeros(0)
        if s.shape != (2,) or not np.all(np.isfinite(s) & (s > 0)):
            raise ValueError(f"{name}: expected (width, height) positive numbers, got {size!r}")
        sizes.append(s)
    scale = sizes[1] / sizes[0]
    return (uv + 0.5) * scale - 0.5


__all__.append("rescale_pixels")
