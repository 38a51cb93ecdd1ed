"""Draw the augmented view: annotations, registered pre-operative structures, target, planned path, HUD.

All drawing is OpenCV (anti-aliased, sub-pixel coordinates with `shift`), onto a copy of an RGB
frame. The frame is the undistorted image by default (the thesis overlays onto undistorted frames
seen by a distortion-free virtual camera); pass `distort=True` to draw onto the raw image.

Frames: the pose is `world_from_camera` (a SyncedPose); annotations are in the world frame; the
scene's meshes and path are in the model frame, registered by `world_from_model`, so
`camera_from_model = inv(world_from_camera) @ world_from_model`.

- Annotations: points / labels as discs whose radius is the projection of a sphere of
  `marker_radius_mm` (r_px = f R / distance, clipped to [2, 30] px): nearer is bigger; polylines as
  anti-aliased lines; hidden parts (behind the predicted depth) faint and thin.
- Structures: silhouettes from the mesh (front faces projected and filled together in one vectorised
  scanline pass, on the faces' bounding box only, at most `MASK_SIDE_PX` fine and scaled up), drawn
  translucent and outlined (cv2.findContours) on that region as an X-ray view: critical
  structures lie behind the mucosa, so they are not depth-tested. The target is highlighted (thick
  outline, stronger fill, label with its distance; an arrow at the border when it is out of view).
- Planned path: rings of `ring_radius_mm` perpendicular to the path every `ring_spacing_mm`,
  projected; ring parts behind the predicted surface are not drawn.
- HUD: tracking status, pose age, latency, warnings, on translucent dark strips at the top left.

Display resolution: the image and `camera` are at the display's size (the twin renders >= 512 x 512,
a device 1280 x 720 or 1920 x 1080); text, the HUD, line widths, marker radius bounds and arrows are
sized from it by one helper, `DisplayScale.for_image(h, w)`. The depth map may be at the network's
(smaller) size of the same aspect (within 1 %): annotation and ring occlusion look depth up at the
display pixel mapped into it (`geometry.camera.rescale_pixels`, as `ar.annotations`).

Tracking not OK (STALE / INVALID / MISSING, or no pose): a red border and a banner
"TRACKING <STATUS>", and nothing drawn from the pose (no anatomy, no annotations) - never a
silent wrong overlay.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Iterable, Mapping, Sequence

import cv2
import numpy as np
import trimesh

from endoar.ar.annotations import Annotation, AnnotationKind, AnnotationStore, _map_size, project_annotations
from endoar.checks import check_shape
from endoar.errors import ShapeError
from endoar.geometry.camera import CameraModel, rescale_pixels
from endoar.geometry.transforms import check_transform, invert_transform
from endoar.streams.synced import SyncedPose

__all__ = [
    "OverlayLayers",
    "OverlayScene",
    "HudInfo",
    "DisplayScale",
    "COLOURS",
    "render_overlay",
    "structure_mask",
    "path_rings",
]

logger = logging.getLogger(__name__)

_SHIFT = 4
_SCALE = 1 << _SHIFT
_FONT = cv2.FONT_HERSHEY_SIMPLEX

#: RGB colours by structure name prefix, plus the overlay's own elements.
COLOURS: dict[str, tuple[int, int, int]] = {
    "carotid": (230, 40, 40),
    "optic_nerve": (250, 210, 40),
    "target": (40, 230, 120),
    "structure": (200, 80, 220),
    "path": (40, 200, 250),
    "annotation": (255, 140, 0),
    "hidden": (170, 170, 170),
    "ok": (60, 220, 60),
    "caution": (255, 190, 0),
    "danger": (255, 40, 40),
    "stale": (230, 20, 20),
    "text": (255, 255, 255),
}


def _colour(name: str, colours: Mapping[str, tuple[int, int, int]]) -> tuple[int, int, int]:
    if name in colours:
        return tuple(int(c) for c in colours[name])
    for prefix, col in colours.items():
        if name.startswith(prefix):
            return tuple(int(c) for c in col)
    return tuple(int(c) for c in colours.get("structure", COLOURS["structure"]))


@dataclass(frozen=True)
class OverlayLayers:
    """Which layers to draw (all on by default)."""

    annotations: bool = True
    labels: bool = True
    hidden_annotations: bool = True  # draw occluded annotation parts faintly
    structures: bool = True
    fill_structures: bool = True
    outline_structures: bool = True
    target: bool = True
    path: bool = True
    hud: bool = True
    structure_alpha: float = 0.3
    target_alpha: float = 0.45

    def __post_init__(self) -> None:
        for name in ("structure_alpha", "target_alpha"):
            a = getattr(self, name)
            if not 0.0 <= a <= 1.0:
                raise ValueError(f"{name}: expected a value in [0, 1], got {a}")


def path_rings(path_model, radius_mm: float, spacing_mm: float, points_per_ring: int = 24) -> np.ndarray:
    """Rings perpendicular to a path: (R, P, 3) points, mm, path frame.

    The path is resampled every `spacing_mm` of arc length (first ring one spacing in); each ring
    is a circle of `radius_mm` in the plane normal to the local tangent (central differences).
    """
    from endoar.ar.annotations import resample_polyline

    p = check_shape(path_model, "K 3", name="path_model")
    if len(p) < 2:
        raise ShapeError(f"path_model: expected >= 2 points, got {len(p)}")
    if not (radius_mm > 0 and spacing_mm > 0):
        raise ValueError(f"radius_mm, spacing_mm: expected > 0, got {radius_mm}, {spacing_mm}")
    samples, s = resample_polyline(p, spacing_mm)
    dense, _ = resample_polyline(p, min(spacing_mm, 0.5))
    s_dense = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))]
    tang = np.gradient(dense, s_dense, axis=0)
    tang = np.stack([np.interp(s, s_dense, tang[:, k]) for k in range(3)], axis=1)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    ref = np.where(np.abs(tang[:, 2:3]) < 0.9, np.array([[0.0, 0.0, 1.0]]), np.array([[1.0, 0.0, 0.0]]))
    a = np.cross(tang, ref)
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b = np.cross(tang, a)
    ang = np.linspace(0.0, 2 * np.pi, points_per_ring, endpoint=False)
    rings = samples[:, None] + radius_mm * (np.cos(ang)[None, :, None] * a[:, None] + np.sin(ang)[None, :, None] * b[:, None])
    return rings[1:] if len(rings) > 2 else rings


@dataclass(frozen=True, eq=False)
class OverlayScene:
    """The registered pre-operative plan: structures, target, planned path (model frame).

    Attributes:
        structures: name -> closed trimesh, mm, model frame (outward normals).
        world_from_model: (4, 4) registration, mm (identity by default).
        target: name of the target structure (highlighted), or None.
        path_model: (K, 3) planned path, mm, model frame, or None.
        ring_radius_mm: radius of the path rings, mm.
        ring_spacing_mm: spacing of the rings along the path, mm.
        colours: RGB by name / prefix (`COLOURS`).
    """

    structures: Mapping[str, trimesh.Trimesh] = field(default_factory=dict)
    world_from_model: np.ndarray | None = None
    target: str | None = "target"
    path_model: np.ndarray | None = None
    ring_radius_mm: float = 2.0
    ring_spacing_mm: float = 5.0
    colours: Mapping[str, tuple[int, int, int]] = field(default_factory=lambda: dict(COLOURS))

    def __post_init__(self) -> None:
        wm = np.eye(4) if self.world_from_model is None else check_transform(self.world_from_model, "world_from_model")
        wm = wm.copy()
        wm.setflags(write=False)
        object.__setattr__(self, "world_from_model", wm)
        object.__setattr__(self, "structures", dict(self.structures))
        if self.target is not None and self.target not in self.structures:
            object.__setattr__(self, "target", None)
        rings = None
        if self.path_model is not None:
            rings = path_rings(self.path_model, self.ring_radius_mm, self.ring_spacing_mm)
        object.__setattr__(self, "_rings", rings)
        # per-structure vertex / face arrays, front-face tests need outward normals
        geo = {}
        for name, m in self.structures.items():
            geo[name] = (np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64),
                         np.asarray(m.face_normals, dtype=np.float64))
        object.__setattr__(self, "_geometry", geo)

    @classmethod
    def from_anatomy(cls, anatomy, world_from_model=None, path="centreline", **kwargs) -> "OverlayScene":
        """Scene from an Anatomy: its structures, its "target", and `path` ("centreline" = the
        anatomy's centreline_mm, an (K, 3) array, or None)."""
        if isinstance(path, str):
            if path != "centreline":
                raise ValueError(f"path: expected 'centreline', an array or None, got {path!r}")
            path = anatomy.centreline_mm
        return cls(structures=anatomy.structures, world_from_model=world_from_model, path_model=path, **kwargs)

    @property
    def rings_model(self) -> np.ndarray | None:
        """(R, P, 3) path rings, mm, model frame (None without a path)."""
        return self._rings


@dataclass(frozen=True)
class HudInfo:
    """What the HUD shows besides the pose status.

    Attributes:
        latency_ms: capture-to-display (or capture-to-output) latency, ms (NaN: not shown).
        fps: display rate, Hz (NaN: not shown).
        warnings: lines to show (e.g. guidance messages), most severe first.
        level: "OK" / "CAUTION" / "DANGER" / "UNKNOWN": colour of the warning lines.
    """

    latency_ms: float = float("nan")
    fps: float = float("nan")
    warnings: tuple[str, ...] = ()
    level: str = "OK"


@dataclass(frozen=True)
class DisplayScale:
    """Sizes of the overlay's text and marks for one display size, px (the one place they are chosen).

    With s = min(h, w) the short side: text grows sub-linearly, font = max(0.3, 0.8 (s / 1080)^0.48)
    (Hershey simplex: 0.8 and 2 px strokes on 1920 x 1080, lines 22 px high; 0.66 on 1280 x 720;
    0.56 on 512 x 512; 0.4 at 256 px and 0.3 at <= 160 px as before), so a small view keeps
    readable text and a large one a compact HUD (status, latency and one warning cover ~6 % of a
    512 x 512 image, ~2.5 % of 1280 x 720, ~1.7 % of 1920 x 1080). Marks grow linearly with s:
    `mark_scale = max(1, s / 256)` multiplies the bounds tuned at 256 px (marker radius [2, 30] px,
    ring width <= 4 px, polyline width <= 6 px); outlines are s / 360 px, thin lines s / 720 px (>= 1).

    Attributes:
        font_scale: cv2.FONT_HERSHEY_SIMPLEX scale.
        font_thickness: stroke of the text, px (also the offset of its dark halo).
        text_height_px: height above the baseline of a line of text, px.
        baseline_px: depth below the baseline, px.
        line_px: pitch of the HUD's lines, px.
        margin_px: inset of the HUD and of clamped labels from the image border, px.
        pad_px: padding around the HUD's text, px.
        gap_px: gap between a marker and its label, px.
        stroke_px: structure outlines, off-screen arrow, px.
        thin_px: marker outlines, hidden (occluded) lines, px.
        mark_scale: factor (>= 1) on the marker-radius and line-width bounds tuned at 256 px.
        arrow_px: length of the off-screen target arrow, px.
        border_px: width of the stale state's red border, px.
        hud_alpha: darkening of the HUD's strips behind the text (0: none); 0.5 from 360 px, none below
            (on a thumbnail the strips would cover more of the view than the text: the halo is enough).
    """

    font_scale: float
    font_thickness: int
    text_height_px: int
    baseline_px: int
    line_px: int
    margin_px: int
    pad_px: int
    gap_px: int
    stroke_px: int
    thin_px: int
    mark_scale: float
    arrow_px: int
    border_px: int
    hud_alpha: float = 0.5

    @classmethod
    def for_image(cls, h: int, w: int) -> "DisplayScale":
        """Sizes for an (h, w) display image.

        >>> DisplayScale.for_image(1080, 1920).font_scale
        0.8
        """
        h, w = int(h), int(w)
        if h <= 0 or w <= 0:
            raise ValueError(f"h, w: expected a positive image size, got ({h}, {w})")
        s = float(min(h, w))
        fs = round(max(0.3, 0.8 * (s / 1080.0) ** 0.48), 3)
        thickness = 2 if fs >= 0.75 else 1
        (_, th), base = cv2.getTextSize("Ag", _FONT, fs, thickness)
        return cls(
            font_scale=fs,
            font_thickness=thickness,
            text_height_px=int(th),
            baseline_px=int(base),
            line_px=int(th + base + max(2, round(0.3 * th))),
            margin_px=int(max(3, round(10 * fs))),
            pad_px=int(max(2, round(6 * fs))),
            gap_px=int(max(3, round(8 * fs))),
            stroke_px=int(max(1, round(s / 360.0))),
            thin_px=int(max(1, round(s / 720.0))),
            mark_scale=max(1.0, s / 256.0),
            arrow_px=int(max(12, round(s / 16.0))),
            border_px=int(max(4, round(s / 64.0))),
            hud_alpha=0.5 if s >= 360 else 0.0,
        )

    def text_width(self, text: str) -> int:
        """Width of `text` drawn by `_text` (halo included), px."""
        return int(cv2.getTextSize(text, _FONT, self.font_scale, self.font_thickness)[0][0] + 2 * self.font_thickness)


# ---------------------------------------------------------------------- projection helpers
def _to_camera(points: np.ndarray, camera_from_x: np.ndarray) -> np.ndarray:
    return points @ camera_from_x[:3, :3].T + camera_from_x[:3, 3]


def _fixed(pix: np.ndarray) -> np.ndarray:
    """Fixed-point pixels for cv2's `shift`; NaN (not drawn by the callers) -> 0, far-off points clipped."""
    pix = np.asarray(pix, dtype=np.float64)
    return np.round(np.clip(np.where(np.isnan(pix), 0.0, pix), -1e6, 1e6) * _SCALE).astype(np.int32)


def structure_mask(mesh_or_geometry, camera: CameraModel, camera_from_model, *, distort: bool = False,
                   near_mm: float = 0.5, supersample: int = 4) -> np.ndarray:
    """Silhouette of a closed mesh in the image: (h, w) bool.

    Front faces (normal towards the camera) with all three vertices beyond `near_mm` are projected
    and filled together (`_fill_triangles`: the union of the pixel centres inside any triangle, one
    vectorised scanline pass; cv2.fillPoly with many polygons would XOR overlaps, and one
    cv2.fillConvexPoly call per face costs ~2 us each). The mask is drawn `supersample` times finer
    and a pixel is set when at least half of it is covered.

    Args:
        mesh_or_geometry: trimesh (outward normals), or (vertices (V, 3), faces (F, 3), face_normals (F, 3)).
        camera: CameraModel.
        camera_from_model: (4, 4), mm.
        distort: project with lens distortion.
        near_mm: faces closer than this are skipped.
        supersample: integer oversampling factor (1: the pixel centres inside a face).
    """
    if isinstance(mesh_or_geometry, trimesh.Trimesh):
        geo = (np.asarray(mesh_or_geometry.vertices, dtype=np.float64), np.asarray(mesh_or_geometry.faces),
               np.asarray(mesh_or_geometry.face_normals, dtype=np.float64))
    else:
        geo = mesh_or_geometry
    w, h = camera.image_size
    out = np.zeros((h, w), dtype=bool)
    roi = _structure_mask_roi(geo, camera, camera_from_model, distort=distort, near_mm=near_mm,
                              supersample=supersample)
    if roi is not None:
        m, x0, y0 = roi
        out[y0:y0 + m.shape[0], x0:x0 + m.shape[1]] = m
    return out


def _structure_mask_roi(geo, camera: CameraModel, camera_from_model, *, distort: bool = False, near_mm: float = 0.5,
                        supersample: int = 4) -> tuple[np.ndarray, int, int] | None:
    """`structure_mask` on the bounding box of the visible faces: (mask (bh, bw) bool, x0, y0), or None when
    nothing is seen (outside the box the mask is False)."""
    v, f, n = geo
    cm = np.asarray(camera_from_model, dtype=np.float64)
    w, h = camera.image_size
    ss = max(1, int(supersample))
    vc = _to_camera(v, cm)
    nc = n @ cm[:3, :3].T
    tri_c = vc[f]  # (F, 3, 3)
    # (column arithmetic rather than reductions over the short axes: those cost more than the sums here)
    front = np.einsum("fi,fi->f", nc, (tri_c[:, 0] + tri_c[:, 1] + tri_c[:, 2]) / 3.0) < 0
    front &= (tri_c[:, 0, 2] > near_mm) & (tri_c[:, 1, 2] > near_mm) & (tri_c[:, 2, 2] > near_mm)
    if not np.any(front):
        return None
    uv = camera.project(vc, distort=distort)
    tri_uv = uv[f[front]]  # (F', 3, 2)
    tri_uv = tri_uv[np.isfinite(tri_uv.reshape(-1, 6).sum(axis=1))]
    tu, tv = tri_uv[..., 0], tri_uv[..., 1]
    lo_u, hi_u = np.minimum(np.minimum(tu[:, 0], tu[:, 1]), tu[:, 2]), np.maximum(np.maximum(tu[:, 0], tu[:, 1]), tu[:, 2])
    lo_v, hi_v = np.minimum(np.minimum(tv[:, 0], tv[:, 1]), tv[:, 2]), np.maximum(np.maximum(tv[:, 0], tv[:, 1]), tv[:, 2])
    on = (hi_u >= -1) & (lo_u <= w) & (hi_v >= -1) & (lo_v <= h)
    tri_uv = tri_uv[on]
    if len(tri_uv) == 0:
        return None
    # work on the bounding box of the visible triangles only, ss times finer
    x0 = int(max(0, np.floor(lo_u[on].min()) - 1))
    y0 = int(max(0, np.floor(lo_v[on].min()) - 1))
    x1 = int(min(w, np.ceil(hi_u[on].max()) + 2))
    y1 = int(min(h, np.ceil(hi_v[on].max()) + 2))
    bw, bh = x1 - x0, y1 - y0
    if bw <= 0 or bh <= 0:
        return None
    # the pixel centre (u, v) of the image is the centre of an ss x ss block of the fine grid
    local = np.clip(tri_uv - [x0, y0], -4 * max(w, h), 5 * max(w, h))
    fine = (local + 0.5) * ss - 0.5
    fine_mask = _fill_triangles((bh * ss, bw * ss), fine)
    if ss == 1:
        return fine_mask, x0, y0
    cover = cv2.resize(fine_mask.view(np.uint8) * np.uint8(255), (bw, bh),
                       interpolation=cv2.INTER_AREA)  # mean coverage, 0..255
    return cover >= 128, x0, y0


def _fill_triangles(shape: tuple[int, int], tri_xy: np.ndarray) -> np.ndarray:
    """Union of filled triangles: (H, W) bool, True at the pixel centres (j, i) inside or on a triangle.

    One scanline pass for all triangles: every (triangle, row) pair gives the span of pixel centres between
    its edge crossings, spans are marked +1 / -1 in a difference image, and a cumulative sum along the rows
    counts the spans covering each pixel (> 0: covered), so overlaps add up instead of cancelling.

    Args:
        shape: (H, W) of the mask, px.
        tri_xy: (T, 3, 2) float vertices (x, y), px (pixel centres at integers).
    """
    hh, ww = int(shape[0]), int(shape[1])
    tri = np.asarray(tri_xy, dtype=np.float64).reshape(-1, 3, 2)
    if not len(tri) or hh <= 0 or ww <= 0:
        return np.zeros((max(hh, 0), max(ww, 0)), dtype=bool)
    x = [np.ascontiguousarray(tri[:, k, 0]) for k in range(3)]
    y = [np.ascontiguousarray(tri[:, k, 1]) for k in range(3)]
    r0 = np.maximum(np.ceil(np.minimum(np.minimum(y[0], y[1]), y[2])), 0).astype(np.int64)
    r1 = np.minimum(np.floor(np.maximum(np.maximum(y[0], y[1]), y[2])), hh - 1).astype(np.int64)
    count = np.maximum(r1 - r0 + 1, 0)
    total = int(count.sum())
    if total == 0:
        return np.zeros((hh, ww), dtype=bool)
    t_of = np.repeat(np.arange(len(tri)), count)
    row = np.arange(total) - np.repeat(np.cumsum(count) - count, count) + np.repeat(r0, count)
    yr = row.astype(np.float64)
    xl = np.full(total, np.inf)
    xr = np.full(total, -np.inf)
    for a, b in ((0, 1), (1, 2), (2, 0)):
        ya, yb, xa = y[a], y[b], x[a]
        lo, hi = np.minimum(ya, yb), np.maximum(ya, yb)
        with np.errstate(invalid="ignore", divide="ignore"):
            slope = np.where(hi > lo, (x[b] - xa) / np.where(hi > lo, yb - ya, 1.0), 0.0)
        lo_p, hi_p = lo[t_of], hi[t_of]
        # a horizontal edge's ends belong to the other two edges
        crosses = (lo_p <= yr) & (yr <= hi_p) & (hi_p > lo_p)
        xe = xa[t_of] + (yr - ya[t_of]) * slope[t_of]
        xl = np.minimum(xl, np.where(crosses, xe, np.inf))
        xr = np.maximum(xr, np.where(crosses, xe, -np.inf))
    j0 = np.maximum(np.ceil(xl), 0)
    j1 = np.minimum(np.floor(xr), ww - 1)
    keep = np.flatnonzero(j0 <= j1)
    start = row[keep] * (ww + 1) + j0[keep].astype(np.int64)
    stop = row[keep] * (ww + 1) + j1[keep].astype(np.int64) + 1
    n = hh * (ww + 1)
    diff = np.bincount(start, minlength=n) - np.bincount(stop, minlength=n)
    return np.cumsum(diff.reshape(hh, ww + 1)[:, :ww], axis=1) > 0


def _blend(img: np.ndarray, mask: np.ndarray, colour, alpha: float) -> None:
    """img = (1 - alpha) img + alpha colour where mask, in place (on the mask's bounding box only)."""
    if alpha <= 0:
        return
    rows = np.flatnonzero(mask.any(axis=1))
    if not len(rows):
        return
    cols = np.flatnonzero(mask.any(axis=0))
    box = (slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1))
    roi, m = img[box], mask[box]
    col = np.asarray(colour, dtype=np.float32)
    blended = np.clip((1.0 - alpha) * roi.astype(np.float32) + alpha * col, 0, 255).astype(np.uint8)
    np.copyto(roi, blended, where=m[..., None])


def _outline(img: np.ndarray, mask: np.ndarray, colour, thickness: int, offset: tuple[int, int] = (0, 0)) -> None:
    """Outline of `mask` (a region of `img` whose top-left pixel is `offset` (x, y)), anti-aliased."""
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE,
                                   offset=(int(offset[0]), int(offset[1])))
    if contours:
        cv2.drawContours(img, contours, -1, tuple(int(c) for c in colour), thickness, cv2.LINE_AA)


def _text(img: np.ndarray, text: str, org, colour, ds: DisplayScale) -> None:
    x, y = int(org[0]), int(org[1])
    # a dark halo from the same stroke shifted by the stroke width (a thicker stroke would also advance each glyph
    # further: OpenCV's Hershey spacing grows with the thickness, and the halo would drift off the text)
    o, fs, t = ds.font_thickness, ds.font_scale, ds.font_thickness
    for dx, dy in ((-o, 0), (o, 0), (0, -o), (0, o)):
        cv2.putText(img, text, (x + dx, y + dy), _FONT, fs, (0, 0, 0), t, cv2.LINE_AA)
    cv2.putText(img, text, (x, y), _FONT, fs, tuple(int(c) for c in colour), t, cv2.LINE_AA)


def _sample_depth(depth: np.ndarray, pix: np.ndarray, image_size=None) -> np.ndarray:
    """Nearest depth at display pixels `pix` (N, 2), mapped into `depth` when it is of another size."""
    h, w = depth.shape
    if image_size is not None and (w, h) != tuple(image_size):
        pix = rescale_pixels(pix, image_size, (w, h))
    iu = np.floor(pix[:, 0] + 0.5)
    iv = np.floor(pix[:, 1] + 0.5)
    ok = np.isfinite(iu + iv) & (iu >= 0) & (iu < w) & (iv >= 0) & (iv < h)
    out = np.full(len(pix), np.nan)
    out[ok] = depth[iv[ok].astype(int), iu[ok].astype(int)]
    return out


# ---------------------------------------------------------------------- layers
#: Structure silhouettes are filled at most this fine (short side, px) and scaled up to the display: filling
#: thousands of triangles costs in proportion to the pixels, and a silhouette needs no more detail than this.
MASK_SIDE_PX = 256


def _mask_camera(camera: CameraModel) -> CameraModel | None:
    """The camera scaled down to `MASK_SIDE_PX` on its short side (None: already that small)."""
    w, h = camera.image_size
    s = MASK_SIDE_PX / min(w, h)
    if s >= 1.0:
        return None
    return camera.scaled((max(1, int(round(w * s))), max(1, int(round(h * s)))))


def _display_mask(geo, camera: CameraModel, small: CameraModel | None, camera_from_model, distort: bool):
    """A structure's silhouette at the display size on its bounding region: (mask (mh, mw) bool, x0, y0) or None.

    With a mask camera (`_mask_camera`) the silhouette is filled at MASK_SIDE_PX and scaled up (linear, half
    coverage). At an integer scale only the filled region (and 2 px of its zero border) is scaled: the same
    pixels as scaling the whole coarse mask (each output pixel reads the same input pixels); at another scale the
    whole mask is.
    """
    if small is None:
        return _structure_mask_roi(geo, camera, camera_from_model, distort=distort)
    roi = _structure_mask_roi(geo, small, camera_from_model, distort=distort)
    if roi is None:
        return None
    m, cx0, cy0 = roi
    (w, h), (sw, sh) = camera.image_size, small.image_size
    k = w // sw
    if k * sw == w and k * sh == h:
        px0, py0 = max(cx0 - 2, 0), max(cy0 - 2, 0)
        px1, py1 = min(cx0 + m.shape[1] + 2, sw), min(cy0 + m.shape[0] + 2, sh)
        crop = np.zeros((py1 - py0, px1 - px0), dtype=np.uint8)
        crop[cy0 - py0:cy0 - py0 + m.shape[0], cx0 - px0:cx0 - px0 + m.shape[1]] = m.view(np.uint8) * np.uint8(255)
        up = cv2.resize(crop, ((px1 - px0) * k, (py1 - py0) * k), interpolation=cv2.INTER_LINEAR) >= 128
        return up, px0 * k, py0 * k
    coarse = np.zeros((sh, sw), dtype=np.uint8)
    coarse[cy0:cy0 + m.shape[0], cx0:cx0 + m.shape[1]] = m.view(np.uint8) * np.uint8(255)
    return cv2.resize(coarse, (w, h), interpolation=cv2.INTER_LINEAR) >= 128, 0, 0


def _draw_structures(img, scene: OverlayScene, camera, camera_from_model, layers: OverlayLayers, distort: bool,
                     camera_centre_model: np.ndarray, ds: DisplayScale) -> None:
    thick = ds.stroke_px
    small = _mask_camera(camera)
    for name, geo in scene._geometry.items():
        is_target = name == scene.target
        if is_target and not layers.target:
            continue
        if not is_target and not layers.structures:
            continue
        colour = _colour(name, scene.colours)
        roi = _display_mask(geo, camera, small, camera_from_model, distort)
        if roi is not None:
            mask, x0, y0 = roi
            region = img[y0:y0 + mask.shape[0], x0:x0 + mask.shape[1]]  # a view: drawn in place
        if is_target:
            centre = geo[0].mean(axis=0)
            dist = float(np.linalg.norm(centre - camera_centre_model))
            if roi is not None and np.any(mask):
                if layers.fill_structures:
                    _blend(region, mask, colour, layers.target_alpha)
                _outline(img, mask, colour, 2 * thick + 1, (x0, y0))
                ys, xs = np.nonzero(mask)
                if layers.labels:
                    text = f"TARGET {dist:.0f} mm"
                    tw = ds.text_width(text)
                    x = min(max(xs.mean() + x0 - 0.5 * tw, ds.margin_px), img.shape[1] - tw - ds.margin_px)
                    _text(img, text, (x, max(ds.text_height_px + ds.margin_px, ys.min() + y0 - ds.gap_px)), colour,
                          ds)
            else:
                _target_arrow(img, camera, camera_from_model, centre, colour, dist, layers.labels, ds)
        elif roi is not None:
            if layers.fill_structures:
                _blend(region, mask, colour, layers.structure_alpha)
            if layers.outline_structures:
                _outline(img, mask, colour, thick, (x0, y0))


def _target_arrow(img, camera, camera_from_model, centre_model, colour, dist: float, label: bool,
                  ds: DisplayScale) -> None:
    """An arrow at the image border towards an off-screen (or behind-the-camera) target."""
    w, h = camera.image_size
    c = _to_camera(centre_model[None], camera_from_model)[0]
    direction = c[:2] if c[2] <= 0 else (camera.project(c[None], distort=False)[0] - [camera.cx, camera.cy])
    norm = float(np.linalg.norm(direction))
    if norm == 0 or not np.isfinite(norm):
        return
    d = direction / norm
    inset = max(12.0, ds.margin_px + ds.stroke_px)
    half = np.array([w / 2.0 - inset, h / 2.0 - inset])
    scale = float(np.min(half / np.maximum(np.abs(d), 1e-9)))
    tip = np.array([camera.cx, camera.cy]) + d * scale
    tail = tip - d * ds.arrow_px
    cv2.arrowedLine(img, tuple(int(x) for x in tail), tuple(int(x) for x in tip), colour, max(2, ds.stroke_px),
                    cv2.LINE_AA, tipLength=0.4)
    if label:
        text = f"target {dist:.0f} mm"
        tw = ds.text_width(text)
        x = min(max(min(tail[0], tip[0]) - 0.5 * tw * (1 + d[0]), ds.margin_px), w - tw - ds.margin_px)
        y = min(tail[1], tip[1]) - ds.gap_px - ds.stroke_px  # above the arrow, or below it at the top border
        if y < ds.text_height_px + ds.margin_px:
            y = max(tail[1], tip[1]) + ds.gap_px + ds.stroke_px + ds.text_height_px
        y = min(y, h - ds.baseline_px - ds.margin_px)
        _text(img, text, (x, y), colour, ds)


def _draw_path(img, scene: OverlayScene, camera, camera_from_model, depth, distort: bool, ds: DisplayScale) -> None:
    rings = scene.rings_model
    if rings is None:
        return
    colour = _colour("path", scene.colours)
    f = 0.5 * (camera.fx + camera.fy)
    # every ring's points at once (the same per-point arithmetic as one ring at a time), then drawn ring by ring
    n_rings, n = rings.shape[:2]
    pc_all = np.stack([_to_camera(ring, camera_from_model) for ring in rings])  # (R, P, 3)
    front = np.flatnonzero(~np.any(pc_all[:, :, 2] <= 0.5, axis=1))
    if not len(front):
        return
    pc_all = pc_all[front]
    pix_all = camera.project(pc_all.reshape(-1, 3), distort=distort)
    vis_all = np.isfinite(pix_all).all(axis=1)
    if depth is not None:
        d = _sample_depth(depth, pix_all, camera.image_size)
        z = pc_all[:, :, 2].ravel()
        vis_all &= ~(np.isfinite(d) & (z > d + 0.5 + 0.05 * d))
    vis_all = vis_all.reshape(len(front), n)
    pts_all = _fixed(pix_all).reshape(len(front), n, 2)
    dists = np.linalg.norm(pc_all.mean(axis=1), axis=1)
    for r in np.flatnonzero(vis_all.any(axis=1)):
        vis, pts = vis_all[r], pts_all[r]
        thick = int(np.clip(round(f * 0.25 / max(float(dists[r]), 1e-6)), 1, round(4 * ds.mark_scale)))
        if vis.all():
            cv2.polylines(img, [pts], True, colour, thick, cv2.LINE_AA, shift=_SHIFT)
        else:
            for i in np.flatnonzero(vis & np.roll(vis, -1)):
                j = (i + 1) % n
                cv2.line(img, (int(pts[i, 0]), int(pts[i, 1])), (int(pts[j, 0]), int(pts[j, 1])), colour, thick,
                         cv2.LINE_AA, shift=_SHIFT)


def _marker_radius(f: float, radius_mm: float, distance_mm: float, mark_scale: float = 1.0) -> float:
    """Projected radius of a sphere of `radius_mm`, clipped to [2, 30] px x `mark_scale` (DisplayScale)."""
    return float(np.clip(f * radius_mm / max(distance_mm, 1e-6), 2.0 * mark_scale, 30.0 * mark_scale))


#: occlusion test settings of `project_annotations` for exact (oracle) depth
EXACT_DEPTH_OCCLUSION = {"tolerance_mm": 0.25, "relative_tolerance": 0.0, "occlusion_window": 1}


def _draw_annotations(img, items: Sequence[Annotation], camera, world_from_camera, depth, layers: OverlayLayers,
                      distort: bool, marker_radius_mm: float, colours, occlusion: dict | None = None,
                      ds: DisplayScale | None = None, projected: Sequence | None = None) -> None:
    if not items:
        return
    if projected is None or [p.id for p in projected] != [a.id for a in items]:
        projected = project_annotations(items, camera, world_from_camera, depth, distort=distort, **(occlusion or {}))
    f = 0.5 * (camera.fx + camera.fy)
    col = _colour("annotation", colours)
    hidden_col = _colour("hidden", colours)
    ds = ds or DisplayScale.for_image(*img.shape[:2])
    k = ds.mark_scale
    for a, pa in zip(items, projected):
        pix, vis, dist = pa.pixels, pa.visible, pa.distance_mm
        finite = np.isfinite(pix).all(axis=1) & (dist > 0)
        # far outside the view (e.g. beside the lens, where the distortion polynomial throws points to
        # ~1e9 px): nothing to draw, and cv2 would overflow its int coordinates
        h, w = img.shape[:2]
        finite &= (np.abs(np.nan_to_num(pix[:, 0], nan=0.0) - 0.5 * w) < 2.0 * w) & (
            np.abs(np.nan_to_num(pix[:, 1], nan=0.0) - 0.5 * h) < 2.0 * h)
        if a.kind is AnnotationKind.POLYLINE:
            pts = _fixed(np.where(np.isfinite(pix), pix, 0.0))
            for i in range(len(pts) - 1):
                if not (finite[i] and finite[i + 1]):
                    continue
                both = vis[i] and vis[i + 1]
                if not both and not layers.hidden_annotations:
                    continue
                thick = int(np.clip(round(f * 0.3 / max(dist[i], 1e-6)), 1, round(6 * k))) if both else ds.thin_px
                cv2.line(img, tuple(pts[i]), tuple(pts[i + 1]), col if both else hidden_col, thick, cv2.LINE_AA,
                         shift=_SHIFT)
            anchor = 0
        else:
            if not finite[0]:
                continue
            r = _marker_radius(f, marker_radius_mm, dist[0], k)
            c = tuple(_fixed(pix[0]))
            rr = int(round(r * _SCALE))
            if vis[0]:
                cv2.circle(img, c, rr, col, -1, cv2.LINE_AA, shift=_SHIFT)
                cv2.circle(img, c, rr, (0, 0, 0), ds.thin_px, cv2.LINE_AA, shift=_SHIFT)
            elif layers.hidden_annotations:
                cv2.circle(img, c, rr, hidden_col, ds.thin_px, cv2.LINE_AA, shift=_SHIFT)
            anchor = 0
        if layers.labels and a.label and finite[anchor] and (vis[anchor] or layers.hidden_annotations):
            r = _marker_radius(f, marker_radius_mm, dist[anchor], k)
            _text(img, a.label, (pix[anchor, 0] + r + ds.gap_px, pix[anchor, 1] + 0.5 * ds.text_height_px),
                  col if vis[anchor] else hidden_col, ds)


def _draw_hud(img, pose: SyncedPose | None, hud: HudInfo | None, colours, top: int = 0,
              ds: DisplayScale | None = None) -> tuple[int, int, int, int]:
    """The HUD lines on translucent dark strips at the top left (below the banner `top`).

    Returns the bounding box (x0, y0, x1, y1) of what was drawn, px (x1, y1 exclusive)."""
    ds = ds or DisplayScale.for_image(*img.shape[:2])
    h, w = img.shape[:2]
    status = pose.status.value if pose is not None else "MISSING"
    ok = pose is not None and pose.ok
    age = f"  age {pose.age_ms:.0f} ms" if pose is not None and np.isfinite(pose.age_ms) else ""
    flags = f" ({pose.flags[0]})" if pose is not None and pose.flags and not ok else ""
    lines = [(f"TRACKING {status}{age}{flags}", _colour("ok" if ok else "stale", colours))]
    if hud is not None:
        extra = []
        if np.isfinite(hud.latency_ms):
            extra.append(f"latency {hud.latency_ms:.0f} ms")
        if np.isfinite(hud.fps):
            extra.append(f"{hud.fps:.0f} fps")
        if extra:
            lines.append(("  ".join(extra), _colour("text", colours)))
        wcol = _colour({"DANGER": "danger", "CAUTION": "caution"}.get(hud.level, "text"), colours)
        lines += [(msg, wcol) for msg in hud.warnings]
    # one dark strip per line, as wide as its text (a ragged block: less of the view covered than one box)
    x0, y0 = ds.margin_px, top + ds.margin_px
    x = x0 + ds.pad_px + ds.font_thickness
    y = y0 + ds.pad_px + ds.text_height_px  # first baseline
    x1, y1 = x0, y0
    for i, (text, colour) in enumerate(lines):
        top_i = y0 if i == 0 else y - ds.line_px + ds.baseline_px + ds.pad_px
        bottom_i = y + ds.baseline_px + ds.pad_px
        right_i = min(w, x0 + 2 * ds.pad_px + ds.text_width(text))
        bottom_i = min(h, bottom_i)
        if ds.hud_alpha > 0 and right_i > x0 and bottom_i > top_i:
            strip = img[top_i:bottom_i, x0:right_i]
            strip[:] = (strip.astype(np.float32) * (1.0 - ds.hud_alpha)).astype(np.uint8)
        x1, y1 = max(x1, right_i), max(y1, bottom_i)
        _text(img, text, (x, y), colour, ds)
        y += ds.line_px
    return x0, y0, x1, y1


def _draw_stale(img, pose: SyncedPose | None, colours, ds: DisplayScale | None = None) -> int:
    """Red border and banner; returns the banner's height, px."""
    ds = ds or DisplayScale.for_image(*img.shape[:2])
    h, w = img.shape[:2]
    col = _colour("stale", colours)
    b = min(ds.border_px, h // 2, w // 2)  # a band exactly border_px wide inside the image
    img[:b], img[h - b:], img[:, :b], img[:, w - b:] = col, col, col, col
    status = pose.status.value if pose is not None else "MISSING"
    fs = ds.font_scale * 1.2
    thickness = ds.font_thickness + 1
    text = f"TRACKING {status}"
    (tw, th), base = cv2.getTextSize(text, _FONT, fs, thickness)
    pad = max(4, ds.pad_px)
    bh = th + base + 2 * pad
    cv2.rectangle(img, (0, 0), (w - 1, bh), col, -1)
    cv2.putText(img, text, ((w - tw) // 2, th + pad), _FONT, fs, (255, 255, 255), thickness, cv2.LINE_AA)
    return bh


# ---------------------------------------------------------------------- entry point
def render_overlay(image, camera: CameraModel, pose: SyncedPose | None, *,
                   annotations: AnnotationStore | Iterable[Annotation] = (), scene: OverlayScene | None = None,
                   depth_mm=None, layers: OverlayLayers = OverlayLayers(), hud: HudInfo | None = None,
                   distort: bool = False, marker_radius_mm: float = 0.75, exact_depth: bool = False,
                   display_scale: DisplayScale | None = None, projected: Sequence | None = None) -> np.ndarray:
    """The augmented frame.

    Args:
        image: (h, w, 3) uint8 RGB (or (h, w) grey) frame of `camera`.
        camera: CameraModel of the frame.
        pose: SyncedPose of world_from_camera (`SyncedPose.fixed(T)` for a known pose); None or not
            OK -> the stale state (red border, banner, nothing drawn from the pose).
        annotations: store or iterable of Annotation (world frame).
        scene: registered structures / target / path, or None.
        depth_mm: (h, w) predicted z-depth of this frame, mm, for occlusion of annotations and rings: of the
            image's size, or of another size with the same aspect within 1 % (the network's); display pixels
            are mapped into it with `rescale_pixels`.
        layers: OverlayLayers.
        hud: HudInfo (latency, fps, warnings), drawn when `layers.hud`.
        distort: the frame is the raw (distorted) image.
        marker_radius_mm: physical radius of a point annotation's disc, mm.
        exact_depth: `depth_mm` is exact (the twin's oracle): annotations are occluded by the depth at their own
            sub-pixel position with a 0.25 mm margin, not by the lenient 3x3 max + 1 mm + 5 % meant for network depth.
        display_scale: text / HUD / line / marker sizes; default `DisplayScale.for_image(h, w)`.
        projected: the annotations' `project_annotations` result for this camera, pose, depth and occlusion
            setting (the live chain's annotate stage), so they are not projected twice; used only when it lists the
            same annotations in the same order, else they are projected here.

    Returns:
        (h, w, 3) uint8 RGB, a new array.
    """
    img = np.asarray(image)
    w, h = camera.image_size
    if img.shape[:2] != (h, w) or img.ndim not in (2, 3):
        raise ShapeError(f"image: expected shape ({h}, {w}[, 3]) for image_size {camera.image_size}, got {img.shape}")
    out = cv2.cvtColor(img, cv2.COLOR_GRAY2RGB) if img.ndim == 2 else np.array(img[..., :3], dtype=np.uint8, copy=True)
    out = np.ascontiguousarray(out)
    depth = None
    if depth_mm is not None:
        depth = np.asarray(depth_mm, dtype=np.float64)
        if depth.ndim != 2:
            raise ShapeError(f"depth_mm: expected shape ({h}, {w}) or another (h, w) of the same aspect, "
                             f"got {depth.shape}")
        _map_size(depth.shape, camera.image_size, "depth_mm")  # same aspect within 1 %, else ShapeError
    if display_scale is not None and not isinstance(display_scale, DisplayScale):
        raise TypeError(f"display_scale: expected a DisplayScale or None, got {type(display_scale).__name__}")
    ds = display_scale if display_scale is not None else DisplayScale.for_image(h, w)
    colours = scene.colours if scene is not None else COLOURS
    tracking_ok = pose is not None and pose.ok and np.all(np.isfinite(pose.world_from_tool))
    banner = 0
    if tracking_ok:
        world_from_camera = np.asarray(pose.world_from_tool)
        if scene is not None:
            camera_from_model = invert_transform(world_from_camera) @ scene.world_from_model
            centre_model = (invert_transform(scene.world_from_model) @ world_from_camera)[:3, 3]
            if layers.structures or layers.target:
                _draw_structures(out, scene, camera, camera_from_model, layers, distort, centre_model, ds)
            if layers.path:
                _draw_path(out, scene, camera, camera_from_model, depth, distort, ds)
        if layers.annotations:
            items = annotations.list() if isinstance(annotations, AnnotationStore) else list(annotations)
            _draw_annotations(out, items, camera, world_from_camera, depth, layers, distort, marker_radius_mm,
                              colours, occlusion=EXACT_DEPTH_OCCLUSION if exact_depth else {}, ds=ds,
                              projected=projected)
    else:
        banner = _draw_stale(out, pose, colours, ds)
    if layers.hud:
        _draw_hud(out, pose, hud, colours, top=banner, ds=ds)
    return out
