"""3D annotations anchored in the world (tracker) frame, placed from a clicked pixel and its predicted depth.

Thesis section 4.2.4: a pixel (u, v) picked on the endoscopic view, its predicted z-depth d and the
intrinsics K give the point in the camera frame (eq. 4.2)

    p_camera = K^-1 d [u, v, 1]^T

and the camera pose gives it in the world (eq. 4.3)

    p_world = world_from_camera @ p_camera,   world_from_camera = world_from_tracker @ tracker_from_sensor @ sensor_from_camera

(eq. 4.1, `pipeline.sync.camera_pose_chain`). Stored in the world frame, an annotation does not move
when the scope does: re-projecting it with the new pose (`project_annotations`) puts it back on the
anatomy. Dragging draws a polyline: every drag sample is placed the same way (each with the depth
map and pose of its own frame) and the 3D curve is resampled at a fixed arc-length spacing.

Depth at the click: the median of the finite depths in a (2w + 1)^2 window around the pixel
(rejecting NaN / non-positive values), robust against the per-pixel flicker of monocular depth.
Uncertainty of each point, two numbers, mm:

- lateral (in the re-projected plane, eq. 2.24): sqrt((err_px d / f)^2 + pose_sigma^2), with
  err_px the pixel (click) error and f the focal length in px;
- axial (along the ray): sqrt(depth_sigma^2 + pose_sigma^2), depth_sigma given (the depth model's
  error) or, by default, the window's robust spread (1.4826 MAD).

Pixels and depth maps are in the image the depth was predicted on: the undistorted image in our
pipeline (as in the thesis), so `undistort=False` by default; pass `undistort=True` for raw pixels.

Display vs depth resolution: the camera is the DISPLAY camera (the video's size, where clicks and
drawing happen); the depth map may be at the network's size, of the same aspect within 1 % (else
ShapeError). A display pixel p is mapped into the map with `geometry.camera.rescale_pixels`
(pixel-centre convention, the mapping of `CameraModel.scaled`), the depth is looked up there (nearest
pixel / window, in depth-map pixels), and the point is back-projected through the display camera at
p itself, so it lies on the ray of the pixel clicked. A map of the camera's own size is used as it is.
"""

from __future__ import annotations

import enum
import json
import logging
import threading
import uuid
from collections import OrderedDict
from dataclasses import dataclass
from typing import NamedTuple, Sequence

import numpy as np

from endoar.checks import check_shape
from endoar.errors import DataError, FrameError, ShapeError
from endoar.geometry.camera import CameraModel, rescale_pixels
from endoar.geometry.transforms import check_transform, invert_transform
from endoar.streams.records import now_ns
from endoar.streams.synced import SyncedPose

__all__ = [
    "AnnotationKind",
    "Annotation",
    "AnnotationStore",
    "ProjectedAnnotation",
    "depth_at",
    "place_annotation",
    "place_polyline",
    "resample_polyline",
    "project_annotations",
]

logger = logging.getLogger(__name__)

_FORMAT = "endoar.annotations/1"


class AnnotationKind(str, enum.Enum):
    POINT = "point"
    POLYLINE = "polyline"
    LABEL = "label"


def _ro(a, spec: str, name: str, finite: bool = True) -> np.ndarray:
    arr = np.array(check_shape(a, spec, name=name, finite=finite), dtype=np.float64, copy=True)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class Annotation:
    """A point, polyline or label anchored in the world frame.

    Attributes:
        id: unique id (a short uuid by default).
        kind: AnnotationKind ("point", "polyline" with K >= 2 points, "label": one point with text).
        points_world: (K, 3) float64, mm, world (tracker) frame. Read-only.
        label: text (the label of a "label", an optional name otherwise).
        created_t_ns: host monotonic time of the frame it was made from, ns.
        depth_mm: (K,) z-depth each point was placed at, mm.
        uncertainty_mm: (K, 2) (lateral, axial) 1-sigma uncertainty, mm (module docstring).
        pixels_px: (M, 2) the source pixel(s): the click, or the drag samples, px.
        world_from_camera: (4, 4) the camera pose of the (first) source frame, mm; NaN if unknown.
    """

    id: str
    kind: AnnotationKind
    points_world: np.ndarray
    label: str = ""
    created_t_ns: int = 0
    depth_mm: np.ndarray | None = None
    uncertainty_mm: np.ndarray | None = None
    pixels_px: np.ndarray | None = None
    world_from_camera: np.ndarray | None = None

    def __post_init__(self) -> None:
        kind = AnnotationKind(self.kind)
        pts = _ro(self.points_world, "K 3", "points_world")
        k = len(pts)
        if kind is AnnotationKind.POLYLINE and k < 2:
            raise ShapeError(f"points_world: a polyline needs at least 2 points, got {k}")
        if kind is not AnnotationKind.POLYLINE and k != 1:
            raise ShapeError(f"points_world: a {kind.value} has exactly 1 point, got {k}")
        depth = np.full(k, np.nan) if self.depth_mm is None else self.depth_mm
        unc = np.full((k, 2), np.nan) if self.uncertainty_mm is None else self.uncertainty_mm
        pix = np.zeros((0, 2)) if self.pixels_px is None else self.pixels_px
        pose = np.full((4, 4), np.nan) if self.world_from_camera is None else self.world_from_camera
        depth = _ro(np.reshape(np.asarray(depth, dtype=np.float64), -1), "K", "depth_mm", finite=False)
        unc = _ro(unc, "K 2", "uncertainty_mm", finite=False)
        if len(depth) != k or len(unc) != k:
            raise ShapeError(f"depth_mm / uncertainty_mm: expected {k} entries (one per point), "
                             f"got {len(depth)} / {len(unc)}")
        object.__setattr__(self, "id", str(self.id))
        object.__setattr__(self, "kind", kind)
        object.__setattr__(self, "points_world", pts)
        object.__setattr__(self, "label", str(self.label))
        object.__setattr__(self, "created_t_ns", int(self.created_t_ns))
        object.__setattr__(self, "depth_mm", depth)
        object.__setattr__(self, "uncertainty_mm", unc)
        object.__setattr__(self, "pixels_px", _ro(np.reshape(np.asarray(pix, dtype=np.float64), (-1, 2)),
                                                  "M 2", "pixels_px", finite=False))
        object.__setattr__(self, "world_from_camera", _ro(pose, "4 4", "world_from_camera", finite=False))

    @property
    def lateral_mm(self) -> np.ndarray:
        """(K,) lateral 1-sigma, mm."""
        return self.uncertainty_mm[:, 0]

    @property
    def axial_mm(self) -> np.ndarray:
        """(K,) axial 1-sigma, mm."""
        return self.uncertainty_mm[:, 1]

    @property
    def length_mm(self) -> float:
        """Length of the polyline (0 for a point), mm."""
        return float(np.sum(np.linalg.norm(np.diff(self.points_world, axis=0), axis=1)))

    def to_dict(self) -> dict:
        """JSON-ready (NaN becomes None)."""

        def lst(a):
            return np.where(np.isfinite(a), a, np.nan).tolist() if a.size else []

        def clean(x):
            if isinstance(x, list):
                return [clean(v) for v in x]
            return None if isinstance(x, float) and not np.isfinite(x) else x

        return {
            "id": self.id,
            "kind": self.kind.value,
            "points_world": self.points_world.tolist(),
            "label": self.label,
            "created_t_ns": self.created_t_ns,
            "depth_mm": clean(lst(self.depth_mm)),
            "uncertainty_mm": clean(lst(self.uncertainty_mm)),
            "pixels_px": clean(lst(self.pixels_px)),
            "world_from_camera": clean(self.world_from_camera.tolist()),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "Annotation":
        """Inverse of `to_dict`. Raises DataError on missing keys or bad values."""
        if not isinstance(d, dict):
            raise DataError(f"annotation: expected a JSON object, got {type(d).__name__}")
        for key in ("id", "kind", "points_world"):
            if key not in d:
                raise DataError(f"annotation: missing key {key!r} (got keys {sorted(d)})")

        def arr(x):
            if x is None:
                return None
            a = np.array(x, dtype=object)
            a = np.where(a == None, np.nan, a).astype(np.float64)  # noqa: E711 (None -> NaN)
            return a

        try:
            pix = arr(d.get("pixels_px"))
            return cls(
                id=d["id"], kind=d["kind"], points_world=np.asarray(d["points_world"], dtype=np.float64),
                label=d.get("label", ""), created_t_ns=int(d.get("created_t_ns", 0)),
                depth_mm=arr(d.get("depth_mm")), uncertainty_mm=arr(d.get("uncertainty_mm")),
                pixels_px=None if pix is None or pix.size == 0 else pix,
                world_from_camera=arr(d.get("world_from_camera")),
            )
        except (ValueError, TypeError) as exc:
            raise DataError(f"annotation {d.get('id')!r}: malformed ({exc})") from None


# ---------------------------------------------------------------------- depth lookup
#: largest relative difference of aspect (w / h) between a depth map and the image it belongs to
MAX_ASPECT_MISMATCH = 0.01


def _map_size(map_shape, image_size, name: str) -> tuple[int, int] | None:
    """(w, h) of a (h, w) map that differs in size from `image_size` (w, h) at the same aspect; None if equal.

    Raises:
        ShapeError: the aspects differ by more than `MAX_ASPECT_MISMATCH`.
    """
    mh, mw = int(map_shape[0]), int(map_shape[1])
    w, h = int(image_size[0]), int(image_size[1])
    if w <= 0 or h <= 0:
        raise ValueError(f"image_size: expected (width, height) > 0, got {tuple(image_size)}")
    if (mw, mh) == (w, h):
        return None
    if mh <= 0 or mw <= 0 or abs((mw / mh) / (w / h) - 1.0) > MAX_ASPECT_MISMATCH:
        raise ShapeError(
            f"{name}: a ({mh}, {mw}) map (aspect {mw / max(mh, 1):.4f}) for an image of size (w, h) = ({w}, {h}) "
            f"(aspect {w / h:.4f}): expected shape ({h}, {w}) or the same aspect within "
            f"{100 * MAX_ASPECT_MISMATCH:.0f} %")
    return mw, mh


def depth_at(depth_mm, pixel, window: int = 2, *, image_size=None) -> tuple[float, float, int]:
    """Robust depth at a pixel: the median of the valid depths in a (2 window + 1)^2 neighbourhood.

    Args:
        depth_mm: (h, w) z-depth map, mm, NaN / <= 0 invalid.
        pixel: (2,) (u, v), px, in the image of `image_size`; the window is centred on the nearest
            pixel centre of the map.
        window: half size of the window, in pixels of the depth map (0: the pixel alone).
        image_size: (width, height) of the image `pixel` is in (the display), px; default the map's
            own size. Another size of the same aspect (within 1 %) maps the pixel into the map with
            `rescale_pixels`.

    Returns:
        (depth_mm, sigma_mm, n_valid): the median, the robust spread 1.4826 MAD (NaN with < 3 valid
        values) and the number of valid values; depth NaN when none is valid or the pixel is outside.

    Raises:
        ShapeError: not a (h, w) map, a bad pixel, or a map whose aspect differs from `image_size`'s.
    """
    d = np.asarray(depth_mm)
    if d.ndim != 2:
        raise ShapeError(f"depth_mm: expected a (h, w) map, got shape {d.shape}")
    px = check_shape(pixel, "2", name="pixel")
    h, w = d.shape
    if image_size is not None:
        size = _map_size(d.shape, image_size, "depth_mm")
        if size is not None:
            px = rescale_pixels(px, image_size, size)
    u, v = px
    iu, iv = int(np.floor(u + 0.5)), int(np.floor(v + 0.5))
    if not (0 <= iu < w and 0 <= iv < h):
        return float("nan"), float("nan"), 0
    r = int(window)
    patch = np.asarray(d[max(0, iv - r):iv + r + 1, max(0, iu - r):iu + r + 1], dtype=np.float64).ravel()
    vals = patch[np.isfinite(patch) & (patch > 0)]
    if len(vals) == 0:
        return float("nan"), float("nan"), 0
    med = float(np.median(vals))
    sigma = float(1.4826 * np.median(np.abs(vals - med))) if len(vals) >= 3 else float("nan")
    return med, sigma, int(len(vals))


def _pose_matrix(world_from_camera, name: str = "world_from_camera") -> np.ndarray:
    if isinstance(world_from_camera, SyncedPose):
        if not world_from_camera.ok:
            raise FrameError(
                f"{name}: pose status {world_from_camera.status.value} (flags {list(world_from_camera.flags)}, "
                f"age {world_from_camera.age_ms:.0f} ms): refusing to anchor an annotation from it"
            )
        return np.asarray(world_from_camera.world_from_tool)
    return check_transform(world_from_camera, name)


def _sigma_at(depth_sigma_mm, pixel, window_sigma: float, image_size=None) -> float:
    if depth_sigma_mm is None:
        return window_sigma if np.isfinite(window_sigma) else 0.0
    s = np.asarray(depth_sigma_mm, dtype=np.float64)
    if s.ndim == 0:
        return float(s)
    val, _, _ = depth_at(s, pixel, window=0, image_size=image_size)
    return val if np.isfinite(val) else (window_sigma if np.isfinite(window_sigma) else 0.0)


def _place(pixel, depth_map, camera: CameraModel, world_from_camera: np.ndarray, window: int, depth_sigma_mm,
           pixel_error_px: float, pose_sigma_mm: float, undistort: bool):
    """(p_world (3,), depth, (lateral, axial)) or None where the pixel has no valid depth.

    `pixel` is in the display image (`camera`); the depth map may be at another size of the same aspect:
    looked up at the mapped pixel, back-projected through `camera` at `pixel` (on the clicked ray)."""
    d, spread, _n = depth_at(depth_map, pixel, window, image_size=camera.image_size)
    if not np.isfinite(d):
        return None
    p_cam = camera.backproject(np.asarray(pixel, dtype=np.float64)[None], np.array([d]), undistort=undistort)[0]
    if not np.all(np.isfinite(p_cam)):
        return None
    p_world = world_from_camera[:3, :3] @ p_cam + world_from_camera[:3, 3]
    f = 0.5 * (camera.fx + camera.fy)
    lateral = float(np.hypot(pixel_error_px * d / f, pose_sigma_mm))  # eq. 2.24 in quadrature with the pose
    axial = float(np.hypot(_sigma_at(depth_sigma_mm, pixel, spread, camera.image_size), pose_sigma_mm))
    return p_world, d, (lateral, axial)


def place_annotation(pixel, depth_mm, camera: CameraModel, world_from_camera, *, kind: str = "point",
                     label: str = "", window: int = 2, depth_sigma_mm=None, pixel_error_px: float = 1.0,
                     pose_sigma_mm: float = 0.0, t_ns: int | None = None, id: str | None = None,
                     undistort: bool = False) -> Annotation:
    """Anchor a point (or a label) at a clicked pixel's predicted depth (eqs. 4.2-4.3).

    Args:
        pixel: (2,) (u, v) clicked pixel, px, in the image of `camera` (the display).
        depth_mm: (h, w) z-depth map of the frame, mm, NaN invalid: of the camera's size, or of another
            size with the same aspect within 1 % (the network's; the pixel is mapped into it, module doc).
        camera: the camera of the displayed image (its K; distortion only used with `undistort`).
        world_from_camera: (4, 4) float64, mm, or a SyncedPose (refused unless OK).
        kind: "point" or "label".
        label: text.
        window: depth window half size, in depth-map pixels (`depth_at`).
        depth_sigma_mm: depth 1-sigma, mm: a number or a (h, w) map (any size of the same aspect);
            default the window's spread.
        pixel_error_px: click / pixel localisation error, px (lateral uncertainty, eq. 2.24).
        pose_sigma_mm: camera pose position error, mm (tracker RMS, hand-eye), added in quadrature.
        t_ns: the frame's time (default now; a SyncedPose gives its own).
        id: annotation id (default a fresh short uuid).
        undistort: the pixel is in the raw (distorted) image.

    Returns:
        Annotation with one point.

    Raises:
        DataError: no valid depth around the pixel. FrameError: a stale / invalid pose.
        ShapeError: bad shapes, or a depth map whose aspect differs from the camera's.
    """
    if AnnotationKind(kind) is AnnotationKind.POLYLINE:
        raise ValueError("kind: use place_polyline for a polyline")
    pose = _pose_matrix(world_from_camera)
    px = check_shape(pixel, "2", name="pixel")
    got = _place(px, depth_mm, camera, pose, window, depth_sigma_mm, pixel_error_px, pose_sigma_mm, undistort)
    if got is None:
        raise DataError(f"depth_mm: no valid depth within {window} px of pixel ({px[0]:.1f}, {px[1]:.1f})")
    p_world, d, unc = got
    if t_ns is None:
        t_ns = world_from_camera.t_ns if isinstance(world_from_camera, SyncedPose) else now_ns()
    return Annotation(id=id or uuid.uuid4().hex[:12], kind=kind, points_world=p_world[None], label=label,
                      created_t_ns=t_ns, depth_mm=[d], uncertainty_mm=[unc], pixels_px=px[None],
                      world_from_camera=pose)


def resample_polyline(points, spacing_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Resample a polyline at a fixed arc-length spacing, keeping both end points.

    Args:
        points: (N, 3) vertices, mm.
        spacing_mm: arc length between consecutive samples, mm (> 0); the last interval is shorter.

    Returns:
        (samples (K, 3), arc length of each sample (K,)), K >= 2 for a polyline of positive length.
    """
    p = check_shape(points, "N 3", name="points")
    if not spacing_mm > 0:
        raise ValueError(f"spacing_mm: expected > 0, got {spacing_mm}")
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    keep = np.r_[True, seg > 1e-12]
    p = p[keep]
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))]
    total = float(s[-1])
    if total == 0.0:
        return p[:1].copy(), np.zeros(1)
    n = int(np.floor(total / spacing_mm + 1e-9))
    q = np.arange(n + 1) * spacing_mm
    if total - q[-1] > 1e-9 * max(1.0, total):
        q = np.r_[q, total]
    out = np.stack([np.interp(q, s, p[:, k]) for k in range(3)], axis=1)
    return out, q


def place_polyline(pixels, depth_mm, camera: CameraModel, world_from_camera, *, spacing_mm: float = 1.0,
                   label: str = "", window: int = 2, depth_sigma_mm=None, pixel_error_px: float = 1.0,
                   pose_sigma_mm: float = 0.0, t_ns: int | None = None, id: str | None = None,
                   undistort: bool = False) -> Annotation:
    """A polyline from the pixels of a drag, each placed at its depth, resampled in 3D.

    Args:
        pixels: (N, 2) drag samples, px, in the image of `camera` (the display).
        depth_mm: one (h, w) depth map, mm, or a sequence of N maps (one per sample's frame); each of
            the camera's size or of another size with the same aspect (as `place_annotation`).
        camera: CameraModel of the displayed image.
        world_from_camera: (4, 4), (N, 4, 4) (one per sample) float64 mm, a SyncedPose or a
            sequence of N SyncedPoses (each must be OK).
        spacing_mm: arc-length spacing of the result along the 3D curve, mm.
        others: as `place_annotation`.

    Returns:
        Annotation of kind "polyline": points every `spacing_mm` along the curve (both ends kept),
        depth and uncertainty interpolated along the arc length; `pixels_px` the drag samples.

    Raises:
        DataError: fewer than 2 drag samples with valid depth, or a zero-length curve.
    """
    px = check_shape(pixels, "N 2", name="pixels")
    n = len(px)
    maps = depth_mm if isinstance(depth_mm, (list, tuple)) else [depth_mm] * n
    if len(maps) != n:
        raise ShapeError(f"depth_mm: expected one map or {n} maps (one per pixel), got {len(maps)}")
    if isinstance(world_from_camera, (list, tuple)):
        poses = [_pose_matrix(p, f"world_from_camera[{i}]") for i, p in enumerate(world_from_camera)]
    elif isinstance(world_from_camera, SyncedPose):
        poses = [_pose_matrix(world_from_camera)] * n
    else:
        arr = np.asarray(world_from_camera, dtype=np.float64)
        poses = [check_transform(arr, "world_from_camera")] * n if arr.ndim == 2 else \
            [check_transform(m, f"world_from_camera[{i}]") for i, m in enumerate(arr)]
    if len(poses) != n:
        raise ShapeError(f"world_from_camera: expected one pose or {n} poses, got {len(poses)}")
    pts, depths, uncs, used = [], [], [], []
    for i in range(n):
        got = _place(px[i], maps[i], camera, poses[i], window, depth_sigma_mm, pixel_error_px, pose_sigma_mm,
                     undistort)
        if got is None:
            continue
        pts.append(got[0])
        depths.append(got[1])
        uncs.append(got[2])
        used.append(i)
    if len(pts) < 2:
        raise DataError(f"pixels: a polyline needs >= 2 drag samples with valid depth, got {len(pts)} of {n}")
    pts_a = np.asarray(pts)
    samples, q = resample_polyline(pts_a, spacing_mm)
    if len(samples) < 2:
        raise DataError("pixels: the drag samples land on one 3D point (zero-length polyline)")
    # depth / uncertainty along the arc length of the (deduplicated) input curve
    seg = np.linalg.norm(np.diff(pts_a, axis=0), axis=1)
    keep = np.r_[True, seg > 1e-12]
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(pts_a[keep], axis=0), axis=1))]
    dep = np.interp(q, s, np.asarray(depths)[keep])
    unc = np.stack([np.interp(q, s, np.asarray(uncs)[keep][:, k]) for k in range(2)], axis=1)
    if t_ns is None:
        first = world_from_camera[0] if isinstance(world_from_camera, (list, tuple)) else world_from_camera
        t_ns = first.t_ns if isinstance(first, SyncedPose) else now_ns()
    return Annotation(id=id or uuid.uuid4().hex[:12], kind=AnnotationKind.POLYLINE, points_world=samples,
                      label=label, created_t_ns=t_ns, depth_mm=dep, uncertainty_mm=unc, pixels_px=px,
                      world_from_camera=poses[used[0]])


# ---------------------------------------------------------------------- store
class AnnotationStore:
    """A bounded, thread-safe, ordered collection of annotations (oldest evicted when full).

    Args:
        capacity: most annotations kept (>= 1); adding beyond it evicts the oldest (logged, counted).
    """

    def __init__(self, capacity: int = 1000) -> None:
        if int(capacity) != capacity or capacity < 1:
            raise ValueError(f"capacity: expected an integer >= 1, got {capacity!r}")
        self.capacity = int(capacity)
        self._items: OrderedDict[str, Annotation] = OrderedDict()
        self._lock = threading.RLock()
        self._version = 0
        self.evicted = 0

    def add(self, annotation: Annotation, replace: bool = False) -> str:
        """Add an annotation; returns its id.

        Raises:
            DataError: an annotation with this id exists and `replace` is False.
        """
        if not isinstance(annotation, Annotation):
            raise TypeError(f"annotation: expected an Annotation, got {type(annotation).__name__}")
        with self._lock:
            if annotation.id in self._items and not replace:
                raise DataError(f"annotation id {annotation.id!r} already in the store (pass replace=True)")
            self._items[annotation.id] = annotation
            self._items.move_to_end(annotation.id)
            while len(self._items) > self.capacity:
                old, _ = self._items.popitem(last=False)
                self.evicted += 1
                logger.warning("annotation store full (%d): evicted the oldest annotation %s", self.capacity, old)
            self._version += 1
        return annotation.id

    def remove(self, annotation_id: str) -> bool:
        """Remove by id; False if it was not there."""
        with self._lock:
            if self._items.pop(str(annotation_id), None) is None:
                return False
            self._version += 1
            return True

    def get(self, annotation_id: str) -> Annotation | None:
        with self._lock:
            return self._items.get(str(annotation_id))

    def list(self) -> list[Annotation]:
        """A snapshot, oldest first."""
        with self._lock:
            return list(self._items.values())

    def clear(self) -> None:
        with self._lock:
            self._items.clear()
            self._version += 1

    @property
    def version(self) -> int:
        """Increments on every change (renderers can cache on it)."""
        return self._version

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)

    def __iter__(self):
        return iter(self.list())

    def __contains__(self, annotation_id) -> bool:
        with self._lock:
            return str(annotation_id) in self._items

    def to_dict(self) -> dict:
        return {"format": _FORMAT, "frame": "world (tracker), mm", "capacity": self.capacity,
                "annotations": [a.to_dict() for a in self.list()]}

    def to_json(self, indent: int | None = None) -> str:
        """JSON text of every annotation (`from_json` restores it)."""
        return json.dumps(self.to_dict(), indent=indent, allow_nan=False)

    @classmethod
    def from_json(cls, text: str, capacity: int | None = None) -> "AnnotationStore":
        """Inverse of `to_json`.

        Raises:
            DataError: invalid JSON, wrong format tag, malformed annotations.
        """
        try:
            doc = json.loads(text)
        except (json.JSONDecodeError, TypeError) as exc:
            raise DataError(f"annotations: not valid JSON ({exc})") from None
        if not isinstance(doc, dict) or doc.get("format") != _FORMAT:
            got = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
            raise DataError(f"annotations: expected format {_FORMAT!r}, got {got!r}")
        items = doc.get("annotations", [])
        store = cls(capacity or max(int(doc.get("capacity", 1000)), len(items), 1))
        for d in items:
            store.add(Annotation.from_dict(d))
        return store


# ---------------------------------------------------------------------- re-projection
class ProjectedAnnotation(NamedTuple):
    """An annotation seen from a camera pose.

    Fields:
        id: the annotation's id.
        pixels: (K, 2) float64 pixels of its points, px (NaN behind the camera).
        visible: (K,) bool: in front of the camera, inside the image, and not behind the surface
            of the depth map (when one is given).
        distance_mm: (K,) distance from the camera centre, mm.
    """

    id: str
    pixels: np.ndarray
    visible: np.ndarray
    distance_mm: np.ndarray


def _occluded(depth_map: np.ndarray, pixels: np.ndarray, z: np.ndarray, tol_mm: float, rel: float,
              window: int = 3, image_size=None) -> np.ndarray:
    """True where the point lies behind the surface around its pixel (vectorised over the points).

    window 3: the surface is the 3x3 max of the finite depths (lenient: for network depth, whose edges are soft);
    window 1: the depth bilinearly interpolated at the point's sub-pixel position (for exact depth; where a
    neighbour is invalid, the max of the finite ones). No finite depth around the pixel: not occluded.
    `pixels` are in an image of `image_size` (w, h) (default the map's size), mapped into the map with
    `rescale_pixels` when it differs (same aspect, checked); the windows are in depth-map pixels."""
    h, w = depth_map.shape
    pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    if image_size is not None:
        size = _map_size(depth_map.shape, image_size, "depth_map")
        if size is not None:
            pixels = rescale_pixels(pixels, image_size, size)
    z = np.asarray(z, dtype=np.float64).reshape(-1)
    out = np.zeros(len(z), dtype=bool)
    u, v = pixels[:, 0], pixels[:, 1]
    ok = np.isfinite(u + v)
    iu = np.floor(np.where(ok, u, -1.0) + 0.5).astype(np.int64)
    iv = np.floor(np.where(ok, v, -1.0) + 0.5).astype(np.int64)
    ok &= (iu >= 0) & (iu < w) & (iv >= 0) & (iv < h)
    if not ok.any():
        return out
    def dm(rows, cols):  # the depths at (rows, cols), invalid ones -inf: they never win a max
        vals = depth_map[rows, cols]
        with np.errstate(invalid="ignore"):
            return np.where(np.isfinite(vals) & (vals > 0), vals, -np.inf)

    idx = np.flatnonzero(ok)
    if window == 1:
        uu, vv = u[idx], v[idx]
        u0 = np.clip(np.floor(uu), 0, w - 2).astype(np.int64)
        v0 = np.clip(np.floor(vv), 0, h - 2).astype(np.int64)
        quad = np.stack([dm(v0, u0), dm(v0, u0 + 1), dm(v0 + 1, u0), dm(v0 + 1, u0 + 1)], axis=1)  # (n, 4)
        fu, fv = np.clip(uu - u0, 0, 1), np.clip(vv - v0, 0, 1)
        wts = np.stack([(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv], axis=1)
        full = np.all(np.isfinite(quad), axis=1)
        bilinear = np.sum(np.where(np.isfinite(quad), quad, 0.0) * wts, axis=1)
        surface = np.where(full, bilinear, quad.max(axis=1))
    else:
        offsets = [(dv, du) for dv in (-1, 0, 1) for du in (-1, 0, 1)]
        neigh = [dm(np.clip(iv[idx] + dv, 0, h - 1), np.clip(iu[idx] + du, 0, w - 1))
                 for dv, du in offsets]  # clipping repeats an edge pixel: the max is unchanged
        surface = np.max(np.stack(neigh, axis=1), axis=1)
    has = np.isfinite(surface)
    out[idx[has]] = z[idx[has]] > surface[has] + tol_mm + rel * surface[has]
    return out


def project_annotations(annotations, camera: CameraModel, world_from_camera, depth_map=None, *,
                        tolerance_mm: float = 1.0, relative_tolerance: float = 0.05,
                        distort: bool = False, occlusion_window: int = 3) -> list[ProjectedAnnotation]:
    """Project stored annotations into a (new) view, with an occlusion test against the predicted depth.

    Args:
        annotations: an AnnotationStore or an iterable of Annotation.
        camera: CameraModel of the view.
        world_from_camera: (4, 4) float64 mm, or a SyncedPose (its matrix is used whatever the status:
            deciding whether to draw from a stale pose is the overlay's job).
        depth_map: (h, w) z-depth of the view, mm (NaN invalid) for the occlusion test; None: no test. Of the
            camera's size, or of another size with the same aspect within 1 % (the network's): each point's
            pixel is mapped into it (`rescale_pixels`), the windows are in depth-map pixels.
        tolerance_mm: a point counts as occluded when its z exceeds the surface depth around its
            pixel by more than tolerance_mm + relative_tolerance * depth.
        relative_tolerance: see tolerance_mm (depth maps err in proportion to depth).
        distort: project with lens distortion (drawing onto the raw image).
        occlusion_window: 3 = 3x3 max of the depth (network depth); 1 = bilinear depth at the point (exact depth).

    Returns:
        One ProjectedAnnotation per annotation, in store order (pixels in the camera's image).

    Raises:
        FrameError: a NaN pose. ShapeError: a depth map that is not (h, w) or of another aspect.
    """
    items: Sequence[Annotation] = annotations.list() if isinstance(annotations, AnnotationStore) else list(annotations)
    if isinstance(world_from_camera, SyncedPose):
        pose = np.asarray(world_from_camera.world_from_tool)
    else:
        pose = check_transform(world_from_camera, "world_from_camera")
    if not np.all(np.isfinite(pose)):
        raise FrameError("world_from_camera: NaN pose (INVALID / MISSING tracking): nothing can be projected")
    camera_from_world = invert_transform(pose)
    dmap = None
    if depth_map is not None:
        dmap = np.asarray(depth_map, dtype=np.float64)
        if dmap.ndim != 2:
            raise ShapeError(f"depth_map: expected shape ({camera.height}, {camera.width}) or another (h, w) of "
                             f"the same aspect, got {dmap.shape}")
        _map_size(dmap.shape, camera.image_size, "depth_map")  # refuse another aspect even with nothing in view
    w, h = camera.image_size
    out = []
    for a in items:
        p_cam = a.points_world @ camera_from_world[:3, :3].T + camera_from_world[:3, 3]
        pix = camera.project(p_cam, distort=distort)
        z = p_cam[:, 2]
        inside = (z > 0) & np.isfinite(pix).all(axis=1)
        inside &= (pix[:, 0] >= -0.5) & (pix[:, 0] <= w - 0.5) & (pix[:, 1] >= -0.5) & (pix[:, 1] <= h - 0.5)
        visible = inside.copy()
        if dmap is not None and np.any(inside):
            visible[inside] &= ~_occluded(dmap, pix[inside], z[inside], tolerance_mm, relative_tolerance,
                                          occlusion_window, image_size=camera.image_size)
        out.append(ProjectedAnnotation(a.id, pix, visible, np.linalg.norm(p_cam, axis=1)))
    return out
