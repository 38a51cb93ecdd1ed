"""The virtual flexible rhinolaryngoscope of the digital twin (thesis section 4.2.1, DESIGN.md section 4).

A wide-angle camera at the tip (about 100 deg horizontal field of view, mild barrel distortion, working
resolution 256 x 256), two point lights beside the lens (the thesis's Unity scene: inverse-square
fall-off), a 6-DoF EM sensor mounted a few mm behind the lens and ~2 mm off the optical axis (its
ground-truth hand-eye transform `sensor_from_camera`), and the observable depth range 0.01-25 mm of the
thesis's virtual camera: surfaces beyond `far_mm` are invalid in the ground-truth depth.

Frames: `camera` is OpenCV's (x right, y down, z forward, mm); `sensor` is the EM sensor coil frame.
`world_from_sensor = world_from_camera @ camera_from_sensor`, with `camera_from_sensor =
inv(sensor_from_camera)` (hand-eye X = `sensor_from_camera`, docs/conventions.md).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from endoar.checks import check_shape
from endoar.errors import DataError
from endoar.geometry.camera import CameraModel
from endoar.geometry.transforms import check_transform, invert_transform, make_transform

__all__ = ["VirtualEndoscope", "DEFAULT_FOV_DEG", "DEFAULT_DIST", "NEAR_MM", "FAR_MM"]

logger = logging.getLogger(__name__)

#: Horizontal field of view of the default scope's ideal pinhole, degrees.
DEFAULT_FOV_DEG = 100.0
#: Mild barrel distortion (k1, k2, p1, p2, k3); monotonic over the whole image (r_d' > 0.5).
DEFAULT_DIST = (-0.25, 0.06, 0.0, 0.0, 0.0)
#: Observable depth range of the thesis's virtual camera, mm (section 4.2.1).
NEAR_MM = 0.01
FAR_MM = 25.0


def _default_camera_from_sensor() -> np.ndarray:
    """EM sensor 2 mm right of the optical axis, 4 mm behind the lens, tilted by a few degrees."""
    rot = Rotation.from_euler("xyz", [3.0, -2.0, 8.0], degrees=True)
    return make_transform(rot.as_matrix(), [2.0, 0.0, -4.0])


@dataclass(frozen=True, eq=False)
class VirtualEndoscope:
    """A flexible rhinolaryngoscope: camera, tip lights, EM sensor mount and depth range.

    Attributes:
        camera: intrinsics and distortion of the tip camera (`CameraModel`).
        light_offsets_mm: (L, 3) float64 positions of the point lights in the camera frame, mm (two,
            beside the lens, by default 1.5 mm left and right of it). Read-only.
        sensor_from_camera: (4, 4) float64 ground-truth hand-eye transform (camera frame -> EM
            sensor frame), mm. Read-only.
        near_mm: nearest observable depth, mm (0.01 in the thesis).
        far_mm: farthest observable depth, mm (25 in the thesis); ground-truth depth beyond is invalid.
        name: label written into datasets.

    Raises (on construction):
        ShapeError / FrameError: malformed lights or sensor transform.
        ValueError: not 0 < near_mm < far_mm.
    """

    camera: CameraModel
    light_offsets_mm: np.ndarray = field(default_factory=lambda: np.array([[-1.5, 0.0, 0.0], [1.5, 0.0, 0.0]]))
    sensor_from_camera: np.ndarray = field(default_factory=lambda: invert_transform(_default_camera_from_sensor()))
    near_mm: float = NEAR_MM
    far_mm: float = FAR_MM
    name: str = "virtual flexible rhinolaryngoscope"

    def __post_init__(self):
        if not isinstance(self.camera, CameraModel):
            raise DataError(f"camera: expected a CameraModel, got {type(self.camera).__name__}")
        lights = np.array(check_shape(self.light_offsets_mm, "L 3", name="light_offsets_mm"), copy=True)
        x = np.array(check_transform(self.sensor_from_camera, name="sensor_from_camera"), copy=True)
        near, far = float(self.near_mm), float(self.far_mm)
        if not (np.isfinite(near) and np.isfinite(far) and 0.0 < near < far):
            raise ValueError(f"near_mm, far_mm: expected 0 < near_mm < far_mm, got near_mm={near}, far_mm={far}")
        lights.setflags(write=False)
        x.setflags(write=False)
        object.__setattr__(self, "light_offsets_mm", lights)
        object.__setattr__(self, "sensor_from_camera", x)
        object.__setattr__(self, "near_mm", near)
        object.__setattr__(self, "far_mm", far)

    # ------------------------------------------------------------------ construction
    @classmethod
    def default(
        cls,
        image_size=(256, 256),
        fov_deg: float = DEFAULT_FOV_DEG,
        dist=DEFAULT_DIST,
        far_mm: float = FAR_MM,
    ) -> "VirtualEndoscope":
        """The default scope: `fov_deg` horizontal field of view, barrel distortion, 0.01-25 mm.

        Args:
            image_size: (width, height), px.
            fov_deg: horizontal field of view of the ideal pinhole, degrees.
            dist: (5,) distortion (k1, k2, p1, p2, k3).
            far_mm: far limit of the observable depth, mm.
        """
        return cls(camera=CameraModel.from_fov(fov_deg, image_size=tuple(image_size), dist=dist), far_mm=far_mm)

    def with_random_lights(self, seed: int) -> "VirtualEndoscope":
        """The same scope with a seeded LED layout (issue 12: light randomisation): 1, 2 or 3 point lights
        (probabilities 0.2, 0.6, 0.2) evenly spaced from a random angle on a circle of radius 1-2.5 mm around the
        lens, up to 0.3 mm in front of or behind the lens plane."""
        rng = np.random.default_rng([int(seed), 0x11E7])
        n = int(rng.choice([1, 2, 3], p=[0.2, 0.6, 0.2]))
        radius = rng.uniform(1.0, 2.5)
        angles = rng.uniform(0.0, 2.0 * np.pi) + 2.0 * np.pi * np.arange(n) / n
        lights = np.stack([radius * np.cos(angles), radius * np.sin(angles), rng.uniform(-0.3, 0.3, n)], axis=1)
        return VirtualEndoscope(camera=self.camera, light_offsets_mm=lights, sensor_from_camera=self.sensor_from_camera,
                                near_mm=self.near_mm, far_mm=self.far_mm, name=self.name)

    def with_image_size(self, image_size) -> "VirtualEndoscope":
        """The same scope imaged at another resolution (`CameraModel.scaled`)."""
        return VirtualEndoscope(
            camera=self.camera.scaled(image_size),
            light_offsets_mm=self.light_offsets_mm,
            sensor_from_camera=self.sensor_from_camera,
            near_mm=self.near_mm,
            far_mm=self.far_mm,
            name=self.name,
        )

    # ------------------------------------------------------------------ frames
    @property
    def camera_from_sensor(self) -> np.ndarray:
        """(4, 4) inverse of `sensor_from_camera` (the thesis's ^cT_s)."""
        return invert_transform(self.sensor_from_camera)

    def world_from_sensor(self, world_from_camera) -> np.ndarray:
        """Ground-truth EM sensor pose(s) for camera pose(s).

        Args:
            world_from_camera: (..., 4, 4) camera poses, mm.

        Returns:
            (..., 4, 4) `world_from_camera @ inv(sensor_from_camera)`.
        """
        return check_transform(world_from_camera, name="world_from_camera") @ self.camera_from_sensor

    def lights_world(self, world_from_camera) -> np.ndarray:
        """(L, 3) light positions in the world frame for one camera pose, mm."""
        pose = check_transform(world_from_camera, name="world_from_camera")
        return self.light_offsets_mm @ pose[:3, :3].T + pose[:3, 3]

    # ------------------------------------------------------------------ depth range
    def clip_depth(self, depth_mm) -> np.ndarray:
        """Ground-truth depth as the scope observes it: NaN outside [near_mm, far_mm].

        Args:
            depth_mm: (H, W) z-depth, mm, NaN where no surface.

        Returns:
            (H, W) float32 copy, NaN where no surface or outside the observable range.
        """
        d = np.array(depth_mm, dtype=np.float32, copy=True)
        with np.errstate(invalid="ignore"):
            d[~((d >= np.float32(self.near_mm)) & (d <= np.float32(self.far_mm)))] = np.nan
        return d

    # ------------------------------------------------------------------ i/o
    def to_dict(self) -> dict:
        """JSON-ready description (camera as `CameraModel.to_dict()`)."""
        return {
            "name": self.name,
            "camera": self.camera.to_dict(),
            "fov_deg": list(self.camera.fov_deg),
            "light_offsets_mm": self.light_offsets_mm.tolist(),
            "sensor_from_camera": self.sensor_from_camera.tolist(),
            "near_mm": self.near_mm,
            "far_mm": self.far_mm,
        }

    @classmethod
    def from_dict(cls, data: dict, source: str = "dict") -> "VirtualEndoscope":
        """Inverse of `to_dict`.

        Raises:
            DataError: missing or malformed keys.
        """
        if not isinstance(data, dict) or "camera" not in data:
            raise DataError(f"{source}: expected an object with key 'camera', got {type(data).__name__}")
        try:
            return cls(
                camera=CameraModel.from_dict(data["camera"], source=f"{source}: camera"),
                light_offsets_mm=np.asarray(data.get("light_offsets_mm", [[-1.5, 0, 0], [1.5, 0, 0]]), dtype=np.float64),
                sensor_from_camera=np.asarray(
                    data.get("sensor_from_camera", invert_transform(_default_camera_from_sensor())), dtype=np.float64
                ),
                near_mm=float(data.get("near_mm", NEAR_MM)),
                far_mm=float(data.get("far_mm", FAR_MM)),
                name=str(data.get("name", "virtual flexible rhinolaryngoscope")),
            )
        except DataError:
            raise
        except (ValueError, TypeError) as exc:
            raise DataError(f"{source}: invalid endoscope: {exc}") from None
