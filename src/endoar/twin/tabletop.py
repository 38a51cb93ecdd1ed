"""The LEGO-like tabletop of thesis section 3.3 under the soft robot, seen by its tip camera, with the
disturbances of Figs. 3.7-3.8.

Frames (docs/conventions.md): `world` is the robot's base frame at rest, +z pointing DOWN along the
unbent robot axis (the `RobotTwin` world); the tip at rest is at (0, 0, 90) mm and its camera 1 mm in
front of the end plate at (0, 0, 91) mm looking along +z (OpenCV axes). The table top is the plane
z = `TABLE_Z_MM` = 130 mm (39 mm in front of the resting camera), +-250 mm wide, with LEGO-like bricks
standing on it (their tops at smaller z). `hand` is the occluder's own frame (x across the palm, y
along the fingers, z through the palm).

Scene: a wooden table with a printed play-mat pattern (features everywhere), bricks on the 8 mm LEGO
grid (2x2, 2x4, 1x6, ... footprints, 6.4-28.8 mm tall, some stacked, a few loose at random angles, studs
as short cylinders), in saturated colours. Bricks under the robot's workspace are kept low so the tip
never meets them (tops at least ~22 mm in front of the camera anywhere the robot reaches).

Image formation (linear radiance, then sRGB encoding):

    L = albedo * (P * s * (1 - c) * sum_i max(0, n . l_i) / r_i^2 + A * s)  + specular (bricks)

the renderer's convention (`endoar.render.shading`): point lights beside the lens (the tip's two LEDs),
inverse-square fall-off, P the LED power (mm^2), A a little ambient room light, `s` the disturbance's
light scale (darkness: the light dimmed to 0 and back), `c` the hand's contact (a hand pressed on the tip
covers the LEDs: the image is the skin's dim, blurred red glow). Fixed exposure by default (darkness is
dark), mild vignetting, Poisson-Gaussian sensor noise seeded by (seed, frame index), clipping at 1, sRGB
transfer curve (its linear toe keeps the dark-frame noise at ~1 grey level). Glare: a portable LED in the
view, a saturated disc with bloom and veiling glare. Motion blur (option): per-pixel flow of the shutter
interval (camera motion from the previous pose, the hand's own velocity), averaged along the flow.

Geometry is real 3-D: the static scene (table, bricks, studs) is ray cast by the renderer's
`RaycastBackend` (embree, float64 hit refinement; or its GL backend), the hand (palm ellipsoid + finger
capsules, a mesh in its own frame) by embree on the pixels its parts' bounding spheres can cover (a full
renderer backend without embreex or with GL), and the two G-buffers are merged by z-depth: the hand
occludes the table exactly, and its features move with the hand, not with the table. Colour is looked up
per hit from the mesh id and face (brick colours), the world point (table texture) or the hand-frame
point (skin).

Scenarios (`SCENARIOS`; intervals placed in proportion to the run's duration, so a 20 s run has every
phase; the thesis ran 100 s clean first):

- `normal`: no disturbance.
- `obstacle` (Fig. 3.7 (2)-(3)): a hand sweeps quickly through the view in random passes, then rests
  covering part of it (it is held in front of the lens, so it follows the camera with a tremor). The
  thesis text has the static hand first and the quick one after; its figure caption, like this, the reverse.
- `occlusion` (Fig. 3.7 (4)): the hand covers the whole view every other 2 s (pressed on the tip).
- `darkness` (Fig. 3.8 (2)): the light ramps down to 0 (only sensor noise), stays off, ramps back.
- `glare` (Fig. 3.8 (3)): a moving bright LED directed at the camera saturates part of the image.
- `temperature`: visually normal; the interval marks the +2 K step of `RobotTwin` (t >= duration / 2).
- `base-motion`: the robot base is displaced and brought back (`Disturbance.world_from_base`); the image
  shows it, the fibre would not (the renderer moves the camera by it).

Example (a 20 s robot run through the glare scenario, written as a folder the VO reads)::

    run = RobotTwin(seed=0).run("sweep", 20.0)
    t_s = (run.camera_t_ns - run.camera_t_ns[0]) / 1e9
    for frame in render_sequence(run.world_from_camera, t_s, "glare", out_dir="glare_run"):
        ...  # frame.rgb, frame.depth_mm, frame.occluder_mask, frame.kind
"""

from __future__ import annotations

import functools
import json
import logging
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from endoar.checks import check_shape
from endoar.errors import DataError
from endoar.geometry.camera import CameraModel
from endoar.geometry.transforms import check_transform, interpolate_transforms, invert_transform, make_transform
from endoar.render.shading import _powi

__all__ = [
    "SCENARIOS",
    "TABLE_Z_MM",
    "REST_WORLD_FROM_CAMERA",
    "SURFACE_KINDS",
    "tabletop_camera",
    "Brick",
    "Disturbance",
    "DisturbanceSchedule",
    "disturbance_schedule",
    "TabletopStyle",
    "TabletopFrame",
    "TabletopScene",
    "render_sequence",
]

logger = logging.getLogger(__name__)

SCENARIOS = ("normal", "obstacle", "occlusion", "darkness", "glare", "temperature", "base-motion")
#: The table top, world (base) frame z, mm (40 mm below the resting tip).
TABLE_Z_MM = 130.0
#: The tip camera of the robot at rest (tip at (0, 0, 90), camera 1 mm in front of the plate).
REST_WORLD_FROM_CAMERA = make_transform(np.eye(3), [0.0, 0.0, 91.0])
#: Values of `TabletopFrame.surface`.
SURFACE_KINDS = {-1: "none", 0: "table", 1: "brick", 2: "stud", 3: "hand"}

_STUD_PITCH_MM = 8.0
_STUD_RADIUS_MM = 2.4
_STUD_HEIGHT_MM = 1.7
_BRICK_GAP_MM = 0.2
_HEIGHTS_MM = (6.4, 9.6, 12.8, 19.2, 28.8)
_FOOTPRINTS = ((2, 2), (2, 4), (1, 6), (1, 4), (1, 2), (2, 3), (2, 6), (1, 8), (1, 1), (2, 8))
_FOOTPRINT_WEIGHTS = (0.16, 0.2, 0.1, 0.12, 0.1, 0.1, 0.07, 0.05, 0.05, 0.05)
#: Linear albedos of LEGO-like colours: red, blue, yellow, green, white, orange, light grey, dark grey, lime, azure.
_BRICK_COLOURS = (
    (0.55, 0.03, 0.02), (0.02, 0.09, 0.42), (0.80, 0.55, 0.01), (0.02, 0.28, 0.06), (0.72, 0.72, 0.68),
    (0.80, 0.22, 0.01), (0.34, 0.35, 0.35), (0.07, 0.07, 0.08), (0.35, 0.58, 0.02), (0.05, 0.38, 0.68),
)
_SKIN_RGB = (0.45, 0.26, 0.18)  # linear albedo of skin
_SKIN_GLOW_RGB = (0.55, 0.10, 0.04)  # light transmitted through skin (red)


# ------------------------------------------------------------------------------------------- camera
def tabletop_camera(image_size=(256, 256), fov_deg: float = 82.0, dist=(-0.1, 0.01, 0.0, 0.0, 0.0)) -> CameraModel:
    """The robot's small endoscopic tip camera.

    With the defaults: 256 x 256 px, fx = fy = 147.2 px, mild barrel distortion k1 = -0.1 (k2 = 0.01 keeps
    the lens monotonic over the whole image, so every pixel has a ray); the distorted image spans ~87 deg
    horizontally and ~116 deg across the diagonal. JSON-writable (`CameraModel.save_json`).

    Args:
        image_size: (width, height), px.
        fov_deg: horizontal field of view of the ideal pinhole, degrees (the lens adds a few).
        dist: (5,) Brown-Conrady (k1, k2, p1, p2, k3).
    """
    return CameraModel.from_fov(fov_deg, image_size=tuple(image_size), dist=dist)


# ------------------------------------------------------------------------------------------- bricks
@dataclass(frozen=True)
class Brick:
    """One LEGO-like brick: a box standing on the table (or on another brick), world frame, mm.

    Attributes:
        centre_xy_mm: (x, y) of the footprint centre.
        yaw_rad: rotation of the footprint about the world z axis (0 on the LEGO grid).
        size_mm: (length along the brick's x, width along its y), mm (n * 8 mm - 0.2 mm gap).
        studs: (nx, ny) stud counts on top (8 mm pitch), or (0, 0).
        z_top_mm: z of the top face (smaller z = higher above the table).
        z_bottom_mm: z of the bottom face (TABLE_Z_MM, or the top of the brick below).
        colour_rgb: linear albedo.
    """

    centre_xy_mm: tuple
    yaw_rad: float
    size_mm: tuple
    studs: tuple
    z_top_mm: float
    z_bottom_mm: float
    colour_rgb: tuple

    @property
    def height_mm(self) -> float:
        """Height of the top face above the table, mm."""
        return TABLE_Z_MM - self.z_top_mm

    def to_dict(self) -> dict:
        return {
            "centre_xy_mm": [float(v) for v in self.centre_xy_mm],
            "yaw_rad": float(self.yaw_rad),
            "size_mm": [float(v) for v in self.size_mm],
            "studs": [int(v) for v in self.studs],
            "z_top_mm": float(self.z_top_mm),
            "z_bottom_mm": float(self.z_bottom_mm),
            "colour_rgb": [float(v) for v in self.colour_rgb],
        }


def _max_height_mm(r_mm: float) -> float:
    """Tallest top (incl. studs) allowed at `r_mm` from the robot axis: the tip reaches ~45 mm
    sideways and up to z ~96 mm, so bricks near the axis stay low."""
    if r_mm < 40.0:
        return 11.5
    if r_mm < 75.0:
        return 21.0
    return 31.0


def _layout_bricks(rng, n_bricks: int, half_mm: float) -> list[Brick]:
    """Place bricks on the 8 mm grid without overlaps (a few loose and rotated, some stacked)."""
    pitch = _STUD_PITCH_MM
    n_cells = int((2 * half_mm - 2 * pitch) // pitch) // 2 * 2
    origin = -n_cells * pitch / 2.0 + pitch / 2.0  # the robot axis is at a cell's centre, not on a seam
    occ = np.zeros((n_cells, n_cells), dtype=bool)
    occ_top = np.zeros((n_cells, n_cells), dtype=bool)  # cells taken by stacked bricks
    ground: list[tuple[int, int, int, int, int]] = []  # (i0, j0, nx, ny, brick index) of grid bricks on the table
    bricks: list[Brick] = []
    colours = np.asarray(_BRICK_COLOURS)
    footprints = np.asarray(_FOOTPRINTS)
    weights = np.asarray(_FOOTPRINT_WEIGHTS) / np.sum(_FOOTPRINT_WEIGHTS)

    def colour():
        c = colours[rng.integers(len(colours))] * rng.uniform(0.9, 1.1)
        return tuple(float(v) for v in np.clip(c, 0.0, 1.0))

    def heights_below(limit):
        ok = [h for h in _HEIGHTS_MM if h + _STUD_HEIGHT_MM <= limit]
        return ok or [_HEIGHTS_MM[0]]

    attempts = 0
    while len(bricks) < n_bricks and attempts < 60 * n_bricks:
        attempts += 1
        nx, ny = footprints[rng.choice(len(footprints), p=weights)]
        if rng.random() < 0.5:
            nx, ny = ny, nx
        if ground and rng.random() < 0.22:  # stack on a grid brick
            i0, j0, gx, gy, k = ground[rng.integers(len(ground))]
            below = bricks[k]
            sx, sy = min(nx, gx), min(ny, gy)
            if sx == gx and sy == gy and rng.random() < 0.7:
                continue  # prefer a smaller brick on top (more corners)
            ii = int(i0 + rng.integers(0, gx - sx + 1))
            jj = int(j0 + rng.integers(0, gy - sy + 1))
            if occ_top[ii:ii + sx, jj:jj + sy].any():
                continue
            cx, cy = origin + (ii + sx / 2.0) * pitch, origin + (jj + sy / 2.0) * pitch
            r_min = _footprint_distance(cx, cy, sx * pitch, sy * pitch)
            room = _max_height_mm(r_min) - below.height_mm
            if room < _HEIGHTS_MM[0] + _STUD_HEIGHT_MM:
                continue
            h = float(rng.choice(heights_below(room)))
            occ_top[ii:ii + sx, jj:jj + sy] = True
            bricks.append(Brick((cx, cy), 0.0, (sx * pitch - _BRICK_GAP_MM, sy * pitch - _BRICK_GAP_MM), (int(sx), int(sy)),
                                below.z_top_mm - h, below.z_top_mm, colour()))
            continue
        loose = rng.random() < 0.12
        i0 = int(rng.integers(0, n_cells - nx + 1))
        j0 = int(rng.integers(0, n_cells - ny + 1))
        cx, cy = origin + (i0 + nx / 2.0) * pitch, origin + (j0 + ny / 2.0) * pitch
        r = math.hypot(cx, cy)
        if rng.random() > (1.0 if r < 140.0 else 0.45):
            continue  # denser under the robot, where the camera looks most
        if loose:
            # a loose brick at a random angle: keep the cells under its bounding circle free
            yaw = float(rng.uniform(0.0, np.pi))
            rad = 0.5 * math.hypot(nx, ny)
            span = int(math.ceil(rad))
            ci, cj = int(round(i0 + nx / 2.0)), int(round(j0 + ny / 2.0))
            a0, a1, b0, b1 = ci - span, ci + span, cj - span, cj + span
            if a0 < 0 or b0 < 0 or a1 > n_cells or b1 > n_cells or occ[a0:a1, b0:b1].any():
                continue
            cx, cy = origin + ci * pitch, origin + cj * pitch
            r_min = max(math.hypot(cx, cy) - rad * pitch, 0.0)
            h = float(rng.choice(heights_below(_max_height_mm(r_min))))
            occ[a0:a1, b0:b1] = True
            bricks.append(Brick((cx, cy), yaw, (nx * pitch - _BRICK_GAP_MM, ny * pitch - _BRICK_GAP_MM), (int(nx), int(ny)),
                                TABLE_Z_MM - h, TABLE_Z_MM, colour()))
            continue
        if occ[i0:i0 + nx, j0:j0 + ny].any():
            continue
        r_min = _footprint_distance(cx, cy, nx * pitch, ny * pitch)
        h = float(rng.choice(heights_below(_max_height_mm(r_min))))
        occ[i0:i0 + nx, j0:j0 + ny] = True
        ground.append((i0, j0, int(nx), int(ny), len(bricks)))
        bricks.append(Brick((cx, cy), 0.0, (nx * pitch - _BRICK_GAP_MM, ny * pitch - _BRICK_GAP_MM), (int(nx), int(ny)),
                            TABLE_Z_MM - h, TABLE_Z_MM, colour()))
    return bricks


def _footprint_distance(cx, cy, sx, sy) -> float:
    """Distance from the robot axis (x = y = 0) to the nearest point of an axis-aligned footprint."""
    dx = max(abs(cx) - sx / 2.0, 0.0)
    dy = max(abs(cy) - sy / 2.0, 0.0)
    return math.hypot(dx, dy)


# the 10 triangles of a box without its bottom, as indices into its 8 corners
# corners: k = 4 * top + 2 * (y > 0) + (x > 0); top = the face at z_top
_BOX_FACES = np.array([
    [4, 5, 7], [4, 7, 6],  # top
    [0, 1, 5], [0, 5, 4],  # -y side
    [2, 6, 7], [2, 7, 3],  # +y side
    [0, 4, 6], [0, 6, 2],  # -x side
    [1, 3, 7], [1, 7, 5],  # +x side
], dtype=np.int64)


def _brick_mesh(bricks):
    """(vertices (8B, 3), faces (10B, 3)) of all brick boxes, world frame."""
    n = len(bricks)
    corners = np.empty((n, 8, 3))
    for b, br in enumerate(bricks):
        hx, hy = br.size_mm[0] / 2.0, br.size_mm[1] / 2.0
        c, s = math.cos(br.yaw_rad), math.sin(br.yaw_rad)
        for k in range(8):
            lx = hx if k & 1 else -hx
            ly = hy if k & 2 else -hy
            corners[b, k] = (br.centre_xy_mm[0] + c * lx - s * ly, br.centre_xy_mm[1] + s * lx + c * ly,
                             br.z_top_mm if k & 4 else br.z_bottom_mm)
    faces = (_BOX_FACES[None] + 8 * np.arange(n)[:, None, None]).reshape(-1, 3)
    return corners.reshape(-1, 3), faces


def _stud_centres(bricks) -> tuple[np.ndarray, np.ndarray]:
    """(S, 3) centres of the studs' top caps (world) and (S,) index of their brick."""
    pts, owner = [], []
    for b, br in enumerate(bricks):
        nx, ny = br.studs
        if nx == 0 or ny == 0:
            continue
        c, s = math.cos(br.yaw_rad), math.sin(br.yaw_rad)
        lx = (np.arange(nx) - (nx - 1) / 2.0) * _STUD_PITCH_MM
        ly = (np.arange(ny) - (ny - 1) / 2.0) * _STUD_PITCH_MM
        gx, gy = np.meshgrid(lx, ly, indexing="ij")
        gx, gy = gx.ravel(), gy.ravel()
        wx = br.centre_xy_mm[0] + c * gx - s * gy
        wy = br.centre_xy_mm[1] + s * gx + c * gy
        pts.append(np.column_stack([wx, wy, np.full(len(wx), br.z_top_mm - _STUD_HEIGHT_MM)]))
        owner.append(np.full(len(wx), b))
    if not pts:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    return np.concatenate(pts), np.concatenate(owner)


def _stud_mesh(centres: np.ndarray, sections: int = 16):
    """(vertices, faces) of open-bottom cylinders (side + top cap) at the given top centres."""
    n = len(centres)
    ang = 2 * np.pi * np.arange(sections) / sections
    ring = np.column_stack([_STUD_RADIUS_MM * np.cos(ang), _STUD_RADIUS_MM * np.sin(ang)])
    per = 2 * sections + 1
    verts = np.empty((n, per, 3))
    verts[:, :sections, :2] = centres[:, None, :2] + ring[None]
    verts[:, :sections, 2] = centres[:, None, 2]  # top ring
    verts[:, sections:2 * sections, :2] = centres[:, None, :2] + ring[None]
    verts[:, sections:2 * sections, 2] = centres[:, None, 2] + _STUD_HEIGHT_MM  # bottom ring (on the brick top)
    verts[:, -1] = centres
    k = np.arange(sections)
    k1 = (k + 1) % sections
    side = np.concatenate([np.column_stack([k, sections + k, sections + k1]), np.column_stack([k, sections + k1, k1])])
    cap = np.column_stack([np.full(sections, 2 * sections), k1, k])
    template = np.concatenate([side, cap])
    faces = (template[None] + per * np.arange(n)[:, None, None]).reshape(-1, 3)
    return verts.reshape(-1, 3), faces


# ----------------------------------------------------------------------------------------- textures
_INKS = (
    (0.02, 0.03, 0.12), (0.25, 0.02, 0.02), (0.02, 0.02, 0.02), (0.80, 0.80, 0.76), (0.02, 0.20, 0.20),
    (0.50, 0.35, 0.02), (0.10, 0.30, 0.05), (0.70, 0.30, 0.25),
)


@functools.lru_cache(maxsize=2)
def _table_texture(seed: int, half_mm: float, texel_mm: float) -> tuple[np.ndarray, ...]:
    """Mip levels (texel, 4x, 16x) of the table's linear albedo: wooden planks with grain and a printed
    play-mat pattern (small polygons, dots and lines in several inks). uint8 = 255 * linear albedo."""
    rng = np.random.default_rng([int(seed), 0x7AB1E])
    n = int(round(2 * half_mm / texel_mm))
    coords = (np.arange(n, dtype=np.float32) + 0.5) * np.float32(texel_mm) - np.float32(half_mm)
    X, Y = np.meshgrid(coords, coords)  # row = y, column = x (image convention)
    warp = cv2.resize(rng.standard_normal((12, 12)).astype(np.float32), (n, n), interpolation=cv2.INTER_CUBIC)
    board_w = 95.0
    board = np.floor((Y + half_mm) / board_w)
    board_tone = rng.uniform(0.82, 1.12, size=int(np.max(board)) + 2).astype(np.float32)[board.astype(np.int64)]
    phase = (Y + 3.0 * warp + 0.015 * X * np.sin(board * 1.7)) / np.float32(3.2)
    grain = (0.5 + 0.5 * np.sin(2 * np.pi * phase)) ** 3
    fibre = cv2.resize(rng.standard_normal((n, max(n // 60, 2))).astype(np.float32), (n, n), interpolation=cv2.INTER_LINEAR)
    seam = np.exp(-0.5 * (((Y + half_mm) - (board + 0.5) * board_w + board_w / 2.0) / 0.35) ** 2)
    wood = np.asarray((0.46, 0.30, 0.16), np.float32)
    shade = board_tone * (1.0 - 0.28 * grain) * (1.0 + 0.07 * fibre) * (1.0 - 0.75 * seam)
    tex = np.clip(wood[None, None] * shade[..., None], 0.0, 1.0)
    img = np.ascontiguousarray(np.rint(tex * 255.0).astype(np.uint8))
    del X, Y, warp, board, board_tone, phase, grain, fibre, seam, shade, tex

    # printed pattern: ~1 shape per 30 mm^2
    area = (2 * half_mm) ** 2
    n_shapes = int(area / 30.0)
    px = 1.0 / texel_mm
    shift = 4
    scale = float(1 << shift)
    centres = rng.uniform(0, n, size=(n_shapes, 2))
    kinds = rng.choice(4, size=n_shapes, p=(0.4, 0.3, 0.2, 0.1))  # polygon, quad, dot, line
    sizes = rng.uniform(1.2, 5.0, size=n_shapes) * px
    inks = rng.integers(len(_INKS), size=n_shapes)
    for ink in range(len(_INKS)):
        colour = tuple(int(round(255 * v)) for v in _INKS[ink])
        polys = []
        for i in np.flatnonzero((inks == ink) & (kinds <= 1)):
            m = 3 if kinds[i] == 0 else 4
            ang = rng.uniform(0, 2 * np.pi) + (np.sort(rng.uniform(0, 2 * np.pi, m)) if m == 3 else np.arange(4) * np.pi / 2)
            rad = sizes[i] * (rng.uniform(0.5, 1.0, m) if m == 3 else np.array([1.0, rng.uniform(0.4, 1.0)] * 2))
            pts = centres[i] + np.column_stack([rad * np.cos(ang), rad * np.sin(ang)])
            polys.append(np.rint(pts * scale).astype(np.int32))
        if polys:
            cv2.fillPoly(img, polys, colour, lineType=cv2.LINE_AA, shift=shift)
        for i in np.flatnonzero((inks == ink) & (kinds == 2)):
            c = np.rint(centres[i] * scale).astype(int)
            cv2.circle(img, (int(c[0]), int(c[1])), int(round(0.5 * sizes[i] * scale)), colour, -1, cv2.LINE_AA, shift)
        for i in np.flatnonzero((inks == ink) & (kinds == 3)):
            a = rng.uniform(0, np.pi)
            d = 1.6 * sizes[i] * np.array([np.cos(a), np.sin(a)])
            p0, p1 = np.rint((centres[i] - d) * scale).astype(int), np.rint((centres[i] + d) * scale).astype(int)
            cv2.line(img, (int(p0[0]), int(p0[1])), (int(p1[0]), int(p1[1])), colour, max(int(round(0.35 * px)), 1),
                     cv2.LINE_AA, shift)
    levels = [img]
    for _ in range(2):
        prev = levels[-1]
        levels.append(cv2.resize(prev, (max(prev.shape[1] // 4, 1), max(prev.shape[0] // 4, 1)), interpolation=cv2.INTER_AREA))
    for lv in levels:
        lv.setflags(write=False)
    return tuple(levels)


# -------------------------------------------------------------------------------------------- hand
def _hand_mesh():
    """A hand-like occluder in its own frame (mm): palm ellipsoid + four finger capsules + thumb.

    x across the palm, y along the fingers (tips at y ~ +121 mm), z through the palm (+-13 mm).

    Returns:
        (trimesh.Trimesh, [(centre (3,), radius)] bounding spheres of the palm and of each finger)."""
    import trimesh

    parts = []
    palm = trimesh.creation.icosphere(subdivisions=3)
    palm.apply_scale([42.0, 48.0, 13.0])
    parts.append(palm)
    spheres = [((0.0, 0.0, 0.0), 48.0 + 0.5)]
    to_y = Rotation.from_euler("x", -90, degrees=True).as_matrix()  # capsule z axis -> hand +y
    fingers = (  # base x, base y, centre-to-centre length, radius, spread deg (towards -x)
        (-27.0, 33.0, 50.0, 7.5, 9.0),
        (-9.5, 40.0, 64.0, 8.5, 3.0),
        (9.5, 41.0, 70.0, 8.8, -1.0),
        (27.0, 37.0, 62.0, 8.5, -6.0),
        (36.0, -6.0, 46.0, 10.0, -52.0),  # thumb
    )
    for bx, by, length, radius, spread in fingers:
        cap = trimesh.creation.capsule(height=length, radius=radius, count=[12, 12])
        rot = Rotation.from_euler("z", spread, degrees=True).as_matrix() @ to_y
        direction = rot @ np.array([0.0, 0.0, 1.0])
        m = make_transform(rot, np.array([bx, by, 0.0]) + direction * length / 2.0)
        cap.apply_transform(m)
        parts.append(cap)
        spheres.append((tuple(m[:3, 3]), length / 2.0 + radius + 0.5))
    verts, faces, off = [], [], 0
    for p in parts:
        verts.append(np.asarray(p.vertices))
        faces.append(np.asarray(p.faces) + off)
        off += len(p.vertices)
    return trimesh.Trimesh(np.concatenate(verts), np.concatenate(faces), process=False), spheres


# ------------------------------------------------------------------------------------ disturbances
@dataclass(frozen=True, eq=False)
class Disturbance:
    """What disturbs the view at one instant (all optional; the default is a clean view).

    Attributes:
        kind: label of the active interval ("normal" outside every interval).
        light_scale: scales all scene light (tip LEDs and room light), 1 = nominal, 0 = complete darkness.
        camera_from_hand: (4, 4) pose of the hand occluder in the camera frame, mm, or None (no hand).
        hand_velocity_camera: (6,) (v mm/s, w rad/s) of the hand in the camera frame (for motion blur):
            d/dt of camera_from_hand's translation, and w with dR/dt = [w]x R.
        hand_contact: 0..1, how far the hand covers the tip LEDs (1: pressed on the tip; the image is the
            skin's transmitted glow).
        glare_camera_mm: (3,) position of a portable LED in the camera frame, mm, or None.
        glare_power: its brightness, 1 = the nominal glare (saturates ~5 % of the image when central).
        world_from_base: (4, 4) displacement of the robot base (base-motion), identity otherwise.
    """

    kind: str = "normal"
    light_scale: float = 1.0
    camera_from_hand: np.ndarray | None = None
    hand_velocity_camera: np.ndarray | None = None
    hand_contact: float = 0.0
    glare_camera_mm: np.ndarray | None = None
    glare_power: float = 0.0
    world_from_base: np.ndarray = field(default_factory=lambda: np.eye(4))

    def __post_init__(self):
        if not (np.isfinite(self.light_scale) and self.light_scale >= 0.0):
            raise ValueError(f"light_scale: expected a finite value >= 0, got {self.light_scale}")
        if not 0.0 <= self.hand_contact <= 1.0:
            raise ValueError(f"hand_contact: expected a value in [0, 1], got {self.hand_contact}")
        if not (np.isfinite(self.glare_power) and self.glare_power >= 0.0):
            raise ValueError(f"glare_power: expected a finite value >= 0, got {self.glare_power}")
        if self.camera_from_hand is not None:
            object.__setattr__(self, "camera_from_hand", check_transform(self.camera_from_hand, name="camera_from_hand"))
        if self.hand_velocity_camera is not None:
            object.__setattr__(self, "hand_velocity_camera",
                               check_shape(self.hand_velocity_camera, "6", name="hand_velocity_camera").astype(np.float64))
        if self.glare_camera_mm is not None:
            object.__setattr__(self, "glare_camera_mm",
                               check_shape(self.glare_camera_mm, "3", name="glare_camera_mm").astype(np.float64))
        object.__setattr__(self, "world_from_base", check_transform(self.world_from_base, name="world_from_base"))

    def to_dict(self) -> dict:
        return {
            "kind": self.kind,
            "light_scale": float(self.light_scale),
            "camera_from_hand": None if self.camera_from_hand is None else self.camera_from_hand.tolist(),
            "hand_velocity_camera": None if self.hand_velocity_camera is None else self.hand_velocity_camera.tolist(),
            "hand_contact": float(self.hand_contact),
            "glare_camera_mm": None if self.glare_camera_mm is None else self.glare_camera_mm.tolist(),
            "glare_power": float(self.glare_power),
            "world_from_base": self.world_from_base.tolist(),
        }


def _min_jerk(x):
    x = np.clip(x, 0.0, 1.0)
    return x**3 * (10 - 15 * x + 6 * x**2)


def _ramp(t, t0, t1):
    """0 before t0, 1 after t1, minimum-jerk in between."""
    if t1 <= t0:
        return float(t >= t0)
    return float(_min_jerk((t - t0) / (t1 - t0)))


def _hand_pose(x_mm, y_mm, depth_mm, psi_rad, tilt=(0.0, 0.0)) -> np.ndarray:
    """camera_from_hand: the palm facing the lens, fingers (+y_hand) rotated by psi in the image plane."""
    rot = Rotation.from_euler("zxy", [psi_rad, tilt[0], tilt[1]]).as_matrix()
    return make_transform(rot, [x_mm, y_mm, depth_mm])


class DisturbanceSchedule:
    """A scenario's disturbances over time: `schedule(t_s) -> Disturbance`, plus its intervals.

    Args:
        scenario: one of `SCENARIOS`.
        duration_s: length of the run, s (> 0); the phases are placed in proportion to it.
        seed: seeds the hand's passes, the glare path and the base displacement.

    Attributes:
        intervals: tuple of (start_s, end_s, kind), in time order, non-overlapping, within [0, duration_s]
            (for shading plots). Kinds: "obstacle-moving", "obstacle-resting", "occlusion" (one per covered
            stretch), "dimming", "darkness", "brightening", "glare", "temperature", "base-motion".
    """

    def __init__(self, scenario: str, duration_s: float, seed: int = 0):
        if scenario not in SCENARIOS:
            raise ValueError(f"scenario: expected one of {SCENARIOS}, got {scenario!r}")
        if not (np.isfinite(duration_s) and duration_s > 0):
            raise ValueError(f"duration_s: expected a finite value > 0, got {duration_s}")
        self.scenario = scenario
        self.duration_s = float(duration_s)
        self.seed = int(seed)
        rng = np.random.default_rng([self.seed, 0xD157, SCENARIOS.index(scenario)])
        D = self.duration_s
        iv: list[tuple[float, float, str]] = []
        self._passes: list[tuple] = []
        if scenario == "obstacle":
            a, b, c = 0.40 * D, 0.60 * D, 0.80 * D
            iv += [(a, b, "obstacle-moving"), (b, c, "obstacle-resting")]
            t = a + 0.05 * (b - a)
            while True:
                dur = float(rng.uniform(0.35, 0.7))
                if t + dur > b:
                    break
                self._passes.append((t, dur, float(rng.uniform(0, 2 * np.pi)), float(rng.uniform(-15, 15)),
                                     float(rng.uniform(24.0, 30.0)), float(rng.uniform(0, 2 * np.pi)),
                                     bool(rng.random() < 0.3), float(rng.uniform(80.0, 140.0))))
                t += dur + float(rng.uniform(0.1, 0.6))
            self._rest = (b, c, float(rng.uniform(0, 2 * np.pi)), rng.uniform(0, 2 * np.pi, 6))
        elif scenario == "occlusion":
            a, b = 0.50 * D, 0.90 * D
            half = min(2.0, (b - a) / 4.0)
            t = a
            while t + half <= b + 1e-9:
                iv.append((t, t + half, "occlusion"))
                t += 2 * half
            self._cover = [(s, e, float(rng.uniform(0, 2 * np.pi)), rng.uniform(0, 2 * np.pi, 3)) for s, e, _ in iv]
        elif scenario == "darkness":
            iv += [(0.35 * D, 0.45 * D, "dimming"), (0.45 * D, 0.65 * D, "darkness"), (0.65 * D, 0.75 * D, "brightening")]
        elif scenario == "glare":
            iv.append((0.50 * D, 0.85 * D, "glare"))
            self._glare_phase = rng.uniform(0, 2 * np.pi, 3)
        elif scenario == "temperature":
            iv.append((0.5 * D, D, "temperature"))  # RobotTwin's +2 K step at t >= duration / 2
        elif scenario == "base-motion":
            iv.append((0.50 * D, 0.85 * D, "base-motion"))
            ang = float(rng.uniform(0, 2 * np.pi))
            self._base = (8.0 * np.cos(ang), 8.0 * np.sin(ang), float(rng.choice([-1.0, 1.0])) * np.radians(3.0))
        self.intervals = tuple((float(s), float(e), k) for s, e, k in iv)

    # -- the schedule ------------------------------------------------------------------------------
    def kind_at(self, t_s: float) -> str:
        """Label of the interval containing t_s ("normal" when none)."""
        for s, e, k in self.intervals:
            if s <= t_s < e:
                return k
        return "normal"

    def __call__(self, t_s: float) -> Disturbance:
        t = float(t_s)
        kind = self.kind_at(t)
        sc = self.scenario
        if sc == "darkness":
            (a, b, _), (_, c, _), (_, d, _) = self.intervals
            light = 1.0 - _ramp(t, a, b) + _ramp(t, c, d)
            return Disturbance(kind=kind, light_scale=float(np.clip(light, 0.0, 1.0)))
        if sc == "glare":
            pos, power = self._glare(t)
            return Disturbance(kind=kind, glare_camera_mm=pos, glare_power=power)
        if sc == "base-motion":
            return Disturbance(kind=kind, world_from_base=self._world_from_base(t))
        if sc in ("obstacle", "occlusion"):
            pose, contact = self._hand(t)
            if pose is None:
                return Disturbance(kind=kind)
            return Disturbance(kind=kind, camera_from_hand=pose, hand_velocity_camera=self._hand_velocity(t),
                               hand_contact=contact)
        return Disturbance(kind=kind)

    # -- hand --------------------------------------------------------------------------------------
    def _hand(self, t: float):
        """(camera_from_hand or None, contact) at t."""
        if self.scenario == "obstacle":
            for t0, dur, ang, offset, depth, psi, partial, reach in self._passes:
                if t0 <= t < t0 + dur:
                    tau = (t - t0) / dur
                    u = np.array([np.cos(ang), np.sin(ang)])
                    perp = np.array([-u[1], u[0]])
                    s = 170.0 - reach * np.sin(np.pi * tau) if partial else 170.0 - 340.0 * float(_min_jerk(tau))
                    xy = s * u + offset * perp
                    return _hand_pose(xy[0], xy[1], depth, psi + 0.4 * tau, (0.15 * np.sin(3 * tau), 0.1)), 0.0
            b, c, alpha, ph = self._rest
            if b <= t < c:
                # enter over 0.5 s, rest with a tremor, leave over the last 0.5 s; fingers point at the centre
                enter = min(0.5, (c - b) / 4.0)
                k = _ramp(t, b, b + enter) * (1.0 - _ramp(t, c - enter, c))
                s = 220.0 - (220.0 - 118.0) * k
                drift = 1.2 * np.array([np.sin(2 * np.pi * 0.23 * t + ph[0]), np.sin(2 * np.pi * 0.19 * t + ph[1])])
                tremor = 0.25 * np.array([np.sin(2 * np.pi * 9.0 * t + ph[2]), np.sin(2 * np.pi * 8.3 * t + ph[3])])
                u = np.array([np.cos(alpha), np.sin(alpha)])
                xy = s * u + drift + tremor
                psi = alpha + np.pi / 2 + np.radians(2.0) * np.sin(2 * np.pi * 0.31 * t + ph[4])
                depth = 27.0 + 0.6 * np.sin(2 * np.pi * 0.27 * t + ph[5])
                return _hand_pose(xy[0], xy[1], depth, psi, (0.05, -0.04)), 0.0
            return None, 0.0
        if self.scenario == "occlusion":
            for s0, e0, alpha, ph in self._cover:
                if s0 <= t < e0:
                    move = min(0.3, (e0 - s0) / 4.0)
                    k = _ramp(t, s0, s0 + move) * (1.0 - _ramp(t, e0 - move, e0))
                    u = np.array([np.cos(alpha), np.sin(alpha)])
                    wobble = 0.4 * np.array([np.sin(2 * np.pi * 0.7 * t + ph[0]), np.sin(2 * np.pi * 0.6 * t + ph[1])])
                    xy = (1.0 - k) * 190.0 * u + k * wobble
                    depth = 30.0 - (30.0 - 14.5) * k  # pressed on the tip: palm 1.5 mm in front of the lens
                    contact = float(np.clip((k - 0.7) / 0.3, 0.0, 1.0))
                    return _hand_pose(xy[0], xy[1], depth, alpha + np.pi / 2 + 0.05 * np.sin(ph[2] + t)), contact
            return None, 0.0
        return None, 0.0

    def _hand_velocity(self, t: float, h: float = 1e-3) -> np.ndarray | None:
        """(v, w) of camera_from_hand by central differences (zeros where the hand appears/vanishes)."""
        p0, _ = self._hand(t - h)
        p1, _ = self._hand(t + h)
        if p0 is None or p1 is None:
            return np.zeros(6)
        v = (p1[:3, 3] - p0[:3, 3]) / (2 * h)
        w = Rotation.from_matrix(p1[:3, :3] @ p0[:3, :3].T).as_rotvec() / (2 * h)
        return np.concatenate([v, w])

    # -- glare -------------------------------------------------------------------------------------
    def _glare(self, t: float):
        if not self.intervals:
            return None, 0.0
        a, b, _ = self.intervals[0]
        if not a <= t < b:
            return None, 0.0
        mid = 0.5 * (a + b)
        fade = 0.15 * (b - a)
        envelope = _ramp(t, a, a + fade) * (1.0 - _ramp(t, b - fade, b))
        power = envelope * (0.85 + 0.15 * np.cos(2 * np.pi * (t - mid) / 2.7))
        ph = self._glare_phase
        z = 22.0 + 3.0 * np.sin(2 * np.pi * (t - mid) / 3.7 + ph[2])
        # the LED is hand-held and wanders about the view; at the peak (mid-phase) it is near the centre
        x = 0.22 * z * np.sin(2 * np.pi * (t - mid) / 3.1) * np.cos(ph[0])
        y = 0.18 * z * np.sin(2 * np.pi * (t - mid) / 2.3 + ph[1]) - 0.18 * z * np.sin(ph[1])
        return np.array([x, y, z]), float(power)

    # -- base ----------------------------------------------------------------------------------------
    def _world_from_base(self, t: float) -> np.ndarray:
        a, b, _ = self.intervals[0]
        edge = 0.3 * (b - a)
        k = _ramp(t, a, a + edge) * (1.0 - _ramp(t, b - edge, b))
        dx, dy, yaw = self._base
        return make_transform(Rotation.from_euler("z", yaw * k).as_matrix(), [dx * k, dy * k, 0.0])

    def to_dict(self) -> dict:
        return {
            "scenario": self.scenario,
            "duration_s": self.duration_s,
            "seed": self.seed,
            "intervals": [[s, e, k] for s, e, k in self.intervals],
        }


def disturbance_schedule(scenario: str, duration_s: float, seed: int = 0) -> DisturbanceSchedule:
    """The disturbances of a named scenario over a run: `schedule(t_s) -> Disturbance` and
    `schedule.intervals` ((start_s, end_s, kind), in order). See `DisturbanceSchedule`.

    Raises:
        ValueError: unknown scenario, or duration_s not > 0.
    """
    return DisturbanceSchedule(scenario, duration_s, seed)


# -------------------------------------------------------------------------------------------- style
@dataclass(frozen=True)
class TabletopStyle:
    """Light, sensor and optics of the tabletop images (linear radiance units: 1 = white, clipped).

    Attributes:
        led_offsets_mm: the tip LEDs in the camera frame, mm (beside the lens on the 20 mm tip cap).
        led_power_mm2: P: a white surface at normal incidence r mm from one LED has L = P / r^2
            (the default puts the table at rest, 39 mm ahead, at ~0.25 for albedo 0.5).
        ambient: room light: L += albedo * ambient.
        background: radiance where no surface is hit (the far room).
        brick_specular, brick_shininess: Blinn-Phong highlights on the plastic.
        vignetting: fraction of light lost at the image corners (quadratic in radius).
        exposure_gain: fixed gain on the radiance (auto_exposure False).
        auto_exposure: set the gain from the frame's mean luminance (off: darkness stays dark).
        exposure_target, exposure_limits: auto-exposure aim (mean linear luminance) and gain bounds.
        read_noise, shot_noise: sensor noise: variance = shot_noise * L + read_noise^2.
        motion_blur: blur along the per-pixel motion during the shutter (camera and hand motion).
        exposure_s: shutter time, s.
        glow: radiance scale of the skin's transmitted glow when the hand covers the LEDs.
        contact_blur_px: defocus of a hand pressed on the lens, px (Gaussian sigma).
        camera_rate_hz: frame rate (frame index = round(t_s * rate) unless given).
    """

    led_offsets_mm: tuple = ((5.0, 0.0, 0.0), (-5.0, 0.0, 0.0))
    led_power_mm2: float = 400.0
    ambient: float = 0.04
    background: float = 0.012
    brick_specular: float = 0.25
    brick_shininess: int = 40
    vignetting: float = 0.3
    exposure_gain: float = 1.0
    auto_exposure: bool = False
    exposure_target: float = 0.18
    exposure_limits: tuple = (0.2, 20.0)
    read_noise: float = 0.0008
    shot_noise: float = 0.0004
    motion_blur: bool = False
    exposure_s: float = 1.0 / 60.0
    glow: float = 0.06
    contact_blur_px: float = 6.0
    camera_rate_hz: float = 30.0

    def to_dict(self) -> dict:
        return {k: (list(map(list, v)) if k == "led_offsets_mm" else list(v) if isinstance(v, tuple) else v)
                for k, v in self.__dict__.items()}


# -------------------------------------------------------------------------------------------- frame
@dataclass(frozen=True, eq=False)
class TabletopFrame:
    """One tip-camera frame of the tabletop with its ground truth. Row v, column u = pixel (u, v).

    Attributes:
        rgb: (h, w, 3) uint8 RGB.
        grey: (h, w) uint8 (cv2 RGB -> grey).
        depth_mm: (h, w) float32 z-depth of the first surface (table, brick or hand), mm; NaN where none.
        occluder_mask: (h, w) bool, True where the hand is the first surface.
        surface: (h, w) int8 `SURFACE_KINDS` (-1 none, 0 table, 1 brick, 2 stud, 3 hand).
        led_intensity: the light scale used (1 nominal, 0 dark; see `Disturbance.light_scale`).
        world_from_camera: (4, 4) the pose rendered (after any base displacement), world = base at rest, mm.
        t_s: time of the frame, s. frame_index: seeds its noise.
        kind: the disturbance label at t_s.
    """

    rgb: np.ndarray
    grey: np.ndarray
    depth_mm: np.ndarray
    occluder_mask: np.ndarray
    surface: np.ndarray
    led_intensity: float
    world_from_camera: np.ndarray
    t_s: float
    frame_index: int
    kind: str = "normal"

    @property
    def occluded_fraction(self) -> float:
        """Fraction of pixels covered by the hand."""
        return float(self.occluder_mask.mean())

    @property
    def saturated_fraction(self) -> float:
        """Fraction of pixels clipped white (all channels 255)."""
        return float(np.all(self.rgb == 255, axis=-1).mean())

    def to_dict(self) -> dict:
        """JSON-ready summary (no images)."""
        d = self.depth_mm[np.isfinite(self.depth_mm)]
        return {
            "t_s": float(self.t_s),
            "frame_index": int(self.frame_index),
            "kind": self.kind,
            "led_intensity": float(self.led_intensity),
            "world_from_camera": self.world_from_camera.tolist(),
            "occluded_fraction": self.occluded_fraction,
            "saturated_fraction": self.saturated_fraction,
            "mean_grey": float(self.grey.mean()),
            "depth_min_mm": float(d.min()) if d.size else None,
            "depth_max_mm": float(d.max()) if d.size else None,
        }


@functools.lru_cache(maxsize=2)
def _srgb_lut(n: int = 16384) -> np.ndarray:
    x = np.arange(n, dtype=np.float64) / (n - 1)
    y = np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1.0 / 2.4) - 0.055)
    return np.clip(np.rint(255.0 * y), 0, 255).astype(np.uint8)


def _make_backend(geometry, camera, backend: str, near_mm: float, far_mm: float, threads: int = 2):
    from endoar.render.raycast import RaycastBackend

    if backend not in ("raycast", "gl", "auto"):
        raise ValueError(f"backend: expected 'raycast', 'gl' or 'auto', got {backend!r}")
    if backend in ("gl", "auto"):
        try:
            from endoar.render.gl import GLBackend

            return GLBackend(geometry, camera, near_mm, far_mm)
        except Exception as exc:  # no EGL context / driver
            warnings.warn(f"OpenGL backend unavailable ({type(exc).__name__}: {exc}); using CPU ray casting",
                          RuntimeWarning, stacklevel=3)
    return RaycastBackend(geometry, camera, near_mm, far_mm, threads=threads)


class _HandCaster:
    """Ray casts the hand (a small moving mesh in its own frame) only where it can be.

    Candidate pixels are the rays within the angular radius of any part's bounding sphere (the palm,
    each finger), so a hand covering a third of the view costs about a third of a full cast. Embree
    (embreex) finds the first hit per candidate ray, as `RaycastBackend` does; points are the camera
    ray (z = 1) times the hit distance (so z is the z-depth) and normals are the smooth corner normals
    of `SceneGeometry`, interpolated with embree's barycentrics. Without embreex, or with GL, the hand
    goes through a full backend of the renderer.
    """

    def __init__(self, geometry, parts, camera: CameraModel, backend: str, near_mm: float = 0.01):
        self.camera = camera
        self.near_mm = float(near_mm)
        self.parts = [(np.asarray(c, dtype=np.float64), float(r)) for c, r in parts]  # bounding spheres, hand frame
        w, h = camera.image_size
        rays = camera.pixel_rays(distorted=True).reshape(-1, 3)
        self._ok = np.all(np.isfinite(rays), axis=1)
        self._rays = np.where(self._ok[:, None], rays, 0.0)
        units = self._rays / np.maximum(np.linalg.norm(self._rays, axis=1, keepdims=True), 1e-12)
        self._units = np.ascontiguousarray(units.T, dtype=np.float32)  # (3, N)
        self._corner_normals = geometry.corner_normals_world.astype(np.float32)
        self._full = None
        self._scene = None
        self._pool = None
        if backend == "raycast":
            try:
                from embreex import rtcore_scene
                from embreex.mesh_construction import TriangleMesh

                verts = geometry.triangles_world.reshape(-1, 3)
                scene = rtcore_scene.EmbreeScene()
                TriangleMesh(scene, verts.astype(np.float32), np.arange(len(verts), dtype=np.int32).reshape(-1, 3))
                self._scene = scene
                from concurrent.futures import ThreadPoolExecutor

                self._pool = ThreadPoolExecutor(2)
            except ImportError:
                self._scene = None
        if self._scene is None:
            self._full = _make_backend(geometry, camera, backend, self.near_mm, 2000.0)

    def _candidates(self, camera_from_mesh: np.ndarray) -> np.ndarray | None:
        """Indices of pixels whose rays may meet a part's bounding sphere (None: all)."""
        rot, t = camera_from_mesh[:3, :3], camera_from_mesh[:3, 3]
        keep = np.zeros(self._units.shape[1], dtype=bool)
        for c_mesh, radius in self.parts:
            c = rot @ c_mesh + t
            dist = float(np.linalg.norm(c))
            if dist <= radius + self.near_mm:
                return None
            cos_lim = math.cos(min(math.asin(radius / dist) + 0.02, math.pi))
            cu = (c / dist).astype(np.float32)
            keep |= (self._units[0] * cu[0] + self._units[1] * cu[1] + self._units[2] * cu[2]) >= cos_lim
        keep &= self._ok
        return np.flatnonzero(keep)

    def render(self, camera_from_mesh: np.ndarray):
        """(points_camera (3, h, w) float32 NaN none, normals_camera (3, h, w) float32, mask (h, w)) or None
        when no pixel can see the mesh (planar arrays)."""
        w, h = self.camera.image_size
        mesh_from_camera = invert_transform(camera_from_mesh)
        if self._full is not None:
            g = self._full.render(mesh_from_camera, normals=True)
            if not g.mask.any():
                return None
            return (np.moveaxis(g.points_camera, -1, 0).astype(np.float32),
                    np.moveaxis(g.normals_camera, -1, 0).astype(np.float32), g.mask)
        sel = self._candidates(camera_from_mesh)
        if sel is None:
            sel = np.flatnonzero(self._ok)
        if len(sel) == 0:
            return None
        from endoar.render.raycast import rows_times

        rays_c = self._rays[sel]
        dirs = rows_times(rays_c, mesh_from_camera[:3, :3]).astype(np.float32)
        origins = (mesh_from_camera[:3, 3] + self.near_mm * dirs).astype(np.float32)

        def cast(lo_hi):
            lo, hi = lo_hi
            out = self._scene.run(origins[lo:hi], dirs[lo:hi], output=1)
            return np.asarray(out["primID"]), np.asarray(out["tfar"]), np.asarray(out["u"]), np.asarray(out["v"])

        n = len(sel)
        if n >= 4096 and self._pool is not None:
            bounds = [(0, n // 2), (n // 2, n)]
            parts = list(self._pool.map(cast, bounds))
            prim, tfar, u, v = (np.concatenate([q[k] for q in parts]) for k in range(4))
        else:
            prim, tfar, u, v = cast((0, n))
        hit = prim >= 0
        if not hit.any():
            return None
        sel, prim, z = sel[hit], prim[hit], (tfar[hit] + np.float32(self.near_mm))
        u, v = u[hit], v[hit]
        cn = self._corner_normals[prim]
        nm = cn[:, 0] * (1.0 - u - v)[:, None] + cn[:, 1] * u[:, None] + cn[:, 2] * v[:, None]
        nm = rows_times(nm, camera_from_mesh[:3, :3].astype(np.float32))
        pc = self._rays[sel].astype(np.float32) * z[:, None]
        flip = np.where(np.einsum("ij,ij->i", nm, pc) > 0, -1.0, 1.0).astype(np.float32)
        nm *= (flip / np.sqrt(np.maximum(np.einsum("ij,ij->i", nm, nm), 1e-24)))[:, None]
        pts = np.full((3, h * w), np.nan, np.float32)
        nrm = np.zeros((3, h * w), np.float32)
        mask = np.zeros(h * w, bool)
        pts[:, sel] = pc.T
        nrm[:, sel] = nm.T
        mask[sel] = True
        return pts.reshape(3, h, w), nrm.reshape(3, h, w), mask.reshape(h, w)

    def close(self):
        if self._full is not None:
            self._full.close()
            self._full = None
        if self._pool is not None:
            self._pool.shutdown(wait=False)
            self._pool = None
        self._scene = None


# -------------------------------------------------------------------------------------------- scene
class TabletopScene:
    """The LEGO-like tabletop under the robot, with its renderer.

    Args:
        seed: seeds the brick layout, the table texture and (with the frame index) the sensor noise.
        camera: the tip camera (default `tabletop_camera()`).
        style: `TabletopStyle`.
        backend: "raycast" (embree, default), "gl" (OpenGL on EGL, falls back with a warning) or "auto".
        n_bricks: bricks to place (fewer if the table fills up).
        studs: model the studs (short cylinders on the brick tops).
        half_size_mm: the table spans [-half, half]^2 in x, y, mm.
        texel_mm: resolution of the table texture, mm.

    Use as a context manager, or call `close()`, to release the backends' threads/contexts.
    """

    def __init__(self, seed: int = 0, camera: CameraModel | None = None, style: TabletopStyle = TabletopStyle(), *,
                 backend: str = "raycast", n_bricks: int = 240, studs: bool = True, half_size_mm: float = 250.0,
                 texel_mm: float = 0.25):
        import trimesh

        from endoar.render.raycast import SceneGeometry

        self.seed = int(seed)
        self.camera = tabletop_camera() if camera is None else camera
        if not isinstance(self.camera, CameraModel):
            raise DataError(f"camera: expected a CameraModel, got {type(self.camera).__name__}")
        if not half_size_mm > 20.0:
            raise ValueError(f"half_size_mm: expected > 20, got {half_size_mm}")
        if int(n_bricks) < 0:
            raise ValueError(f"n_bricks: expected >= 0, got {n_bricks}")
        self.style = style
        self.half_size_mm = float(half_size_mm)
        self.texel_mm = float(texel_mm)
        rng = np.random.default_rng([self.seed, 0x1E60])
        self.bricks: tuple[Brick, ...] = tuple(_layout_bricks(rng, int(n_bricks), self.half_size_mm))
        h = self.half_size_mm
        z = TABLE_Z_MM
        meshes = {"table": trimesh.Trimesh([[-h, -h, z], [h, -h, z], [h, h, z], [-h, h, z]], [[0, 1, 2], [0, 2, 3]],
                                           process=False)}
        face_albedo = [np.zeros((2, 3))]
        if self.bricks:
            v, f = _brick_mesh(self.bricks)
            meshes["bricks"] = trimesh.Trimesh(v, f, process=False)
            face_albedo.append(np.repeat(np.asarray([b.colour_rgb for b in self.bricks]), len(_BOX_FACES), axis=0))
        centres, owner = _stud_centres(self.bricks) if studs else (np.zeros((0, 3)), np.zeros(0, dtype=np.int64))
        if len(centres):
            v, f = _stud_mesh(centres)
            meshes["studs"] = trimesh.Trimesh(v, f, process=False)
            face_albedo.append(np.repeat(np.asarray([self.bricks[i].colour_rgb for i in owner]), len(f) // len(centres), axis=0))
        # surface kinds as mesh ids: table 0, bricks 1, studs 2
        kinds = {"table": 0, "bricks": 1, "studs": 2}
        self._geometry = SceneGeometry.from_meshes(meshes, ids=[kinds[k] for k in meshes])
        self._face_albedo = np.concatenate(face_albedo).astype(np.float32)
        self._face_normals_planar = np.ascontiguousarray(self._geometry.face_normals_world.T, dtype=np.float32)
        self.n_studs = int(len(centres))
        self._static = _make_backend(self._geometry, self.camera, backend, 0.01, 2000.0)
        self.backend = self._static.name
        hand, hand_parts = _hand_mesh()
        self._hand_geometry = SceneGeometry.from_meshes({"hand": hand}, ids=[3])
        self._hand_backend = _HandCaster(self._hand_geometry, hand_parts, self.camera, self.backend)
        hv = np.asarray(hand.vertices)
        self._hand_centre = (hv.min(axis=0) + hv.max(axis=0)) / 2.0
        self._hand_radius = float(np.max(np.linalg.norm(hv - self._hand_centre, axis=1)))
        self._textures = _table_texture(self.seed, self.half_size_mm, self.texel_mm)
        self._init_camera_maps()
        logger.debug("TabletopScene: %d bricks, %d studs, %d faces, backend %s", len(self.bricks), self.n_studs,
                     self._geometry.n_faces, self.backend)

    def _init_camera_maps(self):
        cam = self.camera
        w, h = cam.image_size
        rays = cam.pixel_rays(distorted=True)
        self._rays = rays.astype(np.float32)
        ok = np.all(np.isfinite(rays), axis=-1)
        self._tan_x = float(np.nanmax(np.abs(rays[..., 0])))
        self._tan_y = float(np.nanmax(np.abs(rays[..., 1])))
        uu, vv = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        self._uu, self._vv = uu, vv
        rr2 = ((uu - cam.cx) ** 2 + (vv - cam.cy) ** 2) / max((cam.cx + 0.5) ** 2 + (cam.cy + 0.5) ** 2, 1.0)
        self._vig = np.clip(1.0 - self.style.vignetting * rr2, 0.05, 1.0).astype(np.float32) * ok
        self._lights = np.asarray(self.style.led_offsets_mm, dtype=np.float32)
        check_shape(self._lights, "L 3", name="style.led_offsets_mm")
        n = w * h * 3
        self._noise_pool = np.random.default_rng([self.seed, 0x401CE]).standard_normal(5 * n, dtype=np.float32)
        self._f_mean = 0.5 * (cam.fx + cam.fy)
        self._inv_ray_norm = np.where(ok, 1.0 / np.linalg.norm(np.nan_to_num(rays), axis=-1), 0.0)
        self._brick_arrays = np.array([[b.centre_xy_mm[0], b.centre_xy_mm[1], math.cos(b.yaw_rad), math.sin(b.yaw_rad),
                                        b.size_mm[0] / 2.0, b.size_mm[1] / 2.0, b.z_top_mm, b.z_bottom_mm]
                                       for b in self.bricks]).reshape(-1, 8)
        # low-frequency variation of the skin glow across the image
        g = np.random.default_rng([self.seed, 0x6103]).standard_normal((6, 6)).astype(np.float32)
        self._glow_var = 1.0 + 0.2 * cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)

    # -- helpers -------------------------------------------------------------------------------------
    def _hand_visible(self, camera_from_hand: np.ndarray) -> bool:
        """Conservative frustum test of the hand's bounding sphere."""
        c = camera_from_hand[:3, :3] @ self._hand_centre + camera_from_hand[:3, 3]
        r = self._hand_radius
        if c[2] + r < 0.0:
            return False
        for tan, comp in ((self._tan_x, c[0]), (-self._tan_x, c[0]), (self._tan_y, c[1]), (-self._tan_y, c[1])):
            sgn = 1.0 if tan > 0 else -1.0
            if (sgn * comp - abs(tan) * c[2]) / math.sqrt(1.0 + tan * tan) > r:
                return False
        return True

    def _static_z_bound(self, world_from_camera) -> np.ndarray:
        """(h, w) lower bound of the z-depth of any static surface per pixel: the camera's distance to the
        nearest of the table plane and the brick boxes (less the stud height), over the ray's length."""
        o = world_from_camera[:3, 3]
        dist = max(TABLE_Z_MM - o[2], 0.0)
        if len(self.bricks):
            b = self._brick_arrays
            qx, qy = o[0] - b[:, 0], o[1] - b[:, 1]
            lx, ly = b[:, 2] * qx + b[:, 3] * qy, -b[:, 3] * qx + b[:, 2] * qy
            dx = np.maximum(np.abs(lx) - b[:, 4], 0.0)
            dy = np.maximum(np.abs(ly) - b[:, 5], 0.0)
            dz = np.maximum(np.maximum(b[:, 6] - o[2], o[2] - b[:, 7]), 0.0)
            dist = min(dist, float(np.min(np.sqrt(dx * dx + dy * dy + dz * dz))) - _STUD_HEIGHT_MM)
        return max(dist, 0.0) * self._inv_ray_norm

    def _table_albedo(self, xw, yw, footprint):
        """(h, w, 3) float32 linear albedo of the table at world (x, y), mip-blended by the pixel footprint."""
        half = np.float32(self.half_size_mm)
        lod = np.log2(np.maximum(footprint, 1e-6) / np.float32(self.texel_mm))
        out = None
        for level, tex in enumerate(self._textures):
            texel = np.float32(self.texel_mm * 4.0**level)
            mx = (xw + half) / texel - np.float32(0.5)
            my = (yw + half) / texel - np.float32(0.5)
            smp = cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT).astype(np.float32)
            smp *= np.float32(1.0 / 255.0)
            if out is None:
                out = smp
            else:
                lo = 0.5 + 2.0 * (level - 1)  # blend level-1 -> level over lod in [lo, lo + 1.5]
                mix = np.clip((lod - lo) / 1.5, 0.0, 1.0)
                if not np.any(mix > 0):
                    break
                out += (smp - out) * mix[..., None]
            if level + 1 < len(self._textures) and not np.any(lod > 0.5 + 2.0 * level):
                break
        return out

    # -- rendering -----------------------------------------------------------------------------------
    def render(self, world_from_camera, t_s: float = 0.0, disturbance=None, *, frame_index: int | None = None,
               previous_world_from_camera=None, previous_t_s: float | None = None) -> TabletopFrame:
        """Render one tip-camera frame.

        Args:
            world_from_camera: (4, 4) camera pose, world = the robot base frame at rest, mm (e.g.
                `RobotRun.world_from_camera[k]`). A base displacement of the disturbance is applied on top.
            t_s: time of the frame, s (the schedule's clock).
            disturbance: a `Disturbance`, a `DisturbanceSchedule` (evaluated at t_s) or None (clean).
            frame_index: seeds the sensor noise (default round(t_s * camera_rate_hz)).
            previous_world_from_camera: (4, 4) the previous frame's pose (before base displacement), for
                motion blur of the camera's own motion (style.motion_blur).
            previous_t_s: its time, s.

        Returns:
            TabletopFrame.

        Raises:
            ShapeError / FrameError: a pose is not a rigid (4, 4) transform.
            TypeError: disturbance of another type.
        """
        st = self.style
        if disturbance is None:
            d = Disturbance()
        elif isinstance(disturbance, Disturbance):
            d = disturbance
        elif isinstance(disturbance, DisturbanceSchedule):
            d = disturbance(t_s)
        else:
            raise TypeError(f"disturbance: expected a Disturbance, DisturbanceSchedule or None, got {type(disturbance).__name__}")
        pose = d.world_from_base @ check_transform(world_from_camera, name="world_from_camera")
        idx = int(round(float(t_s) * st.camera_rate_hz)) if frame_index is None else int(frame_index)
        cam = self.camera
        w, h = cam.image_size
        rot = pose[:3, :3]

        camera_from_hand = d.camera_from_hand
        hg = None
        if camera_from_hand is not None and self._hand_visible(camera_from_hand):
            hg = self._hand_backend.render(camera_from_hand)
        if hg is not None and hg[2].all() and np.all(hg[0][2] < self._static_z_bound(pose)):
            # the hand covers every pixel in front of anything static could be: skip the static scene
            p = np.full((3, h, w), np.nan, np.float32)
            n = np.zeros((3, h, w), np.float32)
            surface = np.full((h, w), -1, np.int8)
            face = np.zeros((h, w), np.int32)
        else:
            g = self._static.render(pose, normals=False)
            p = np.moveaxis(g.points_camera, -1, 0).astype(np.float32)  # (3, h, w), NaN none
            surface = g.ids.astype(np.int8)
            face = np.maximum(g.face_ids, 0)
            nw = self._face_normals_planar[:, face]  # world
            r32 = rot.astype(np.float32)
            n = np.stack([r32[0, i] * nw[0] + r32[1, i] * nw[1] + r32[2, i] * nw[2] for i in range(3)])  # R^T n
        hand = np.zeros((h, w), dtype=bool)
        if hg is not None:
            h_p, h_n, h_mask = hg
            with np.errstate(invalid="ignore"):
                hand = h_mask & ~(p[2] <= h_p[2])
            p = np.where(hand, h_p, p)
            n = np.where(hand, h_n, n)
            surface = np.where(hand, np.int8(3), surface)
        hit = surface >= 0
        depth = p[2].copy()
        np.nan_to_num(p, copy=False)
        n *= hit
        facing = n[0] * p[0] + n[1] * p[1] + n[2] * p[2]
        n *= np.where(facing > 0, np.float32(-1.0), np.float32(1.0))  # normals face the camera
        inv_dist = 1.0 / np.maximum(np.sqrt(p[0] * p[0] + p[1] * p[1] + p[2] * p[2]), np.float32(1e-6))
        view = p * -inv_dist  # unit vector to the camera
        cos_v = np.abs(n[0] * view[0] + n[1] * view[1] + n[2] * view[2])

        # albedo: table texture, brick colours, skin
        table = surface == 0
        albedo = self._face_albedo[face]
        if table.any():
            r32 = rot.astype(np.float32)
            t32 = pose[:3, 3].astype(np.float32)
            xw = r32[0, 0] * p[0] + r32[0, 1] * p[1] + r32[0, 2] * p[2] + t32[0]
            yw = r32[1, 0] * p[0] + r32[1, 1] * p[1] + r32[1, 2] * p[2] + t32[1]
            footprint = p[2] / np.float32(self._f_mean) / np.maximum(cos_v, np.float32(0.2))
            albedo = np.where(table[..., None], self._table_albedo(xw, yw, footprint), albedo)
        if hand.any():
            sel = np.flatnonzero(hand)
            albedo.reshape(-1, 3)[sel] = self._skin_albedo(p.reshape(3, -1)[:, sel], camera_from_hand)
        albedo[~hit] = 0.0

        # direct light from the tip LEDs (+ Blinn-Phong on plastic) and ambient room light
        irr = np.zeros((h, w), np.float32)
        spec = np.zeros((h, w), np.float32) if st.brick_specular > 0 else None
        for light in self._lights:
            vec = light[:, None, None] - p
            inv_r2 = 1.0 / np.maximum(vec[0] * vec[0] + vec[1] * vec[1] + vec[2] * vec[2], np.float32(1e-6))
            vec *= np.sqrt(inv_r2)
            cos = np.maximum(n[0] * vec[0] + n[1] * vec[1] + n[2] * vec[2], 0.0)
            irr += cos * inv_r2
            if spec is not None:
                half = vec + view
                half *= 1.0 / np.maximum(np.sqrt(half[0] * half[0] + half[1] * half[1] + half[2] * half[2]), np.float32(1e-6))
                nh = np.maximum(n[0] * half[0] + n[1] * half[1] + n[2] * half[2], 0.0) * (cos > 0)
                spec += inv_r2 * _powi(nh, int(st.brick_shininess))
        light_s = float(d.light_scale)
        contact = float(d.hand_contact)
        direct = np.float32(st.led_power_mm2 * light_s * (1.0 - contact))
        radiance = albedo * (direct * irr + np.float32(st.ambient * light_s))[..., None]
        if spec is not None:
            plastic = (surface == 1) | (surface == 2)
            radiance += (np.float32(st.brick_specular) * direct * spec * plastic)[..., None]
        radiance[~hit] = np.float32(st.background * light_s)
        if contact > 0 and hand.any():
            glow = np.float32(st.glow * light_s * contact) * np.asarray(_SKIN_GLOW_RGB, np.float32) * self._glow_var[..., None]
            radiance += glow * hand[..., None]

        # optics: motion blur, vignetting, defocus of a hand on the lens, glare
        if st.motion_blur:
            radiance = self._motion_blur(radiance, p, hit, hand, pose, d, previous_world_from_camera, previous_t_s, t_s)
        radiance *= self._vig[..., None]
        if contact > 0 and st.contact_blur_px > 0:
            blurred = cv2.GaussianBlur(radiance, (0, 0), st.contact_blur_px)
            radiance += (blurred - radiance) * np.float32(contact)
        if d.glare_camera_mm is not None and d.glare_power > 0:
            radiance += self._glare(d.glare_camera_mm, d.glare_power, depth)

        # sensor: exposure, noise, clipping, sRGB
        gain = float(st.exposure_gain)
        if st.auto_exposure:
            lum = radiance @ np.array([0.2126, 0.7152, 0.0722], np.float32)
            lo, hi = st.exposure_limits
            gain = float(np.clip(st.exposure_target / max(float(lum.mean()), 1e-9), lo, hi))
        if gain != 1.0:
            radiance *= np.float32(gain)
        rng = np.random.default_rng([self.seed, idx, 0xF4A3E])
        n_px = h * w * 3
        start = int(rng.integers(0, len(self._noise_pool) - n_px))
        z = self._noise_pool[start:start + n_px].reshape(h, w, 3)
        np.maximum(radiance, 0.0, out=radiance)
        radiance += np.sqrt(np.float32(st.shot_noise) * radiance + np.float32(st.read_noise**2)) * z
        lut = _srgb_lut()
        rgb = lut[np.clip(radiance * np.float32(len(lut) - 1) + 0.5, 0, len(lut) - 1).astype(np.int32)]
        grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        return TabletopFrame(rgb=rgb, grey=grey, depth_mm=depth, occluder_mask=hand, surface=surface,
                             led_intensity=light_s, world_from_camera=pose, t_s=float(t_s), frame_index=idx, kind=d.kind)

    def _skin_albedo(self, p, camera_from_hand):
        """(..., 3) skin albedo with a faint texture fixed to the hand (p: (3, ...) camera points)."""
        hand_from_camera = invert_transform(camera_from_hand).astype(np.float32)
        r, t = hand_from_camera[:3, :3], hand_from_camera[:3, 3]
        q = [r[i, 0] * p[0] + r[i, 1] * p[1] + r[i, 2] * p[2] + t[i] for i in range(3)]
        var = np.zeros(p.shape[1:], np.float32)
        for (kx, ky, kz, ph, amp) in _SKIN_WAVES:
            arg = np.float32(kx) * q[0] + np.float32(ky) * q[1] + np.float32(kz) * q[2] + np.float32(ph)
            var += np.float32(amp) * np.sin(arg)
        return np.asarray(_SKIN_RGB, np.float32) * (1.0 + var)[..., None]

    def _glare(self, pos_camera, power, depth):
        """(h, w, 3) radiance of a bright LED at pos_camera: a saturated disc, bloom and veiling glare."""
        cam = self.camera
        veil = np.float32(0.02 * power)
        uv = cam.project(np.asarray(pos_camera, dtype=np.float64)[None])[0]
        if not np.all(np.isfinite(uv)) or pos_camera[2] <= 0:
            return np.full(depth.shape + (3,), veil, np.float32)
        w, h = cam.image_size
        iu, iv = int(round(uv[0])), int(round(uv[1]))
        if 0 <= iu < w and 0 <= iv < h and np.isfinite(depth[iv, iu]) and depth[iv, iu] < pos_camera[2]:
            return np.full(depth.shape + (3,), veil, np.float32)  # hidden behind a surface
        r2 = (self._uu - np.float32(uv[0])) ** 2 + (self._vv - np.float32(uv[1])) ** 2
        r_core = np.float32(self._f_mean * 2.5 / pos_camera[2])  # 2.5 mm emitter radius
        s1, s2 = 2.0 * r_core, 6.0 * r_core
        core = np.clip(r_core + 0.5 - np.sqrt(r2), 0.0, 1.0)
        blob = np.float32(power) * (30.0 * core + 1.6 * np.exp(-r2 / (2 * s1 * s1)) + 0.35 * np.exp(-r2 / (2 * s2 * s2)))
        blob = blob.astype(np.float32) + veil
        return blob[..., None] * np.asarray((1.0, 0.98, 0.95), np.float32)  # white LED

    def _motion_blur(self, radiance, pts, hit, hand, pose, d, previous_pose, previous_t_s, t_s):
        """Average the sharp image along each pixel's motion during the shutter [t - exposure, t]."""
        st = self.style
        tau = float(st.exposure_s)
        cam = self.camera
        h, w = hit.shape
        camera_moves = previous_pose is not None and previous_t_s is not None and float(t_s) > float(previous_t_s)
        hand_moves = hand.any() and d.hand_velocity_camera is not None and np.any(d.hand_velocity_camera != 0)
        if tau <= 0 or not (camera_moves or hand_moves):
            return radiance
        pts = np.moveaxis(pts, 0, -1)  # planar (3, h, w) -> (h, w, 3)
        p = np.where(hit[..., None], pts, self._rays * np.float32(1e4)).reshape(-1, 3).astype(np.float64)  # none: far
        if camera_moves:
            prev = d.world_from_base @ check_transform(previous_pose, name="previous_world_from_camera")
            frac = max(0.0, 1.0 - tau / (float(t_s) - float(previous_t_s)))
            open_pose = interpolate_transforms([0.0, 1.0], np.stack([prev, pose]), [frac])[0]
            open_from_now = invert_transform(open_pose) @ pose
        else:
            open_from_now = np.eye(4)
        from endoar.render.raycast import rows_times

        p0 = rows_times(p, open_from_now[:3, :3]) + open_from_now[:3, 3]
        if hand_moves:
            v, om = d.hand_velocity_camera[:3], d.hand_velocity_camera[3:]
            c_h = d.camera_from_hand
            r_open = Rotation.from_rotvec(-om * tau).as_matrix() @ c_h[:3, :3]
            c_h_open = make_transform(r_open, c_h[:3, 3] - v * tau)
            hand_open_from_now = c_h_open @ invert_transform(c_h)  # camera-anchored hand
            hm = hand.ravel()
            p0[hm] = rows_times(p[hm], hand_open_from_now[:3, :3]) + hand_open_from_now[:3, 3]
        uv0 = cam.project(p0).reshape(h, w, 2)
        fx = np.nan_to_num(self._uu - uv0[..., 0].astype(np.float32))  # image motion during the shutter, px
        fy = np.nan_to_num(self._vv - uv0[..., 1].astype(np.float32))
        length = float(np.sqrt(np.max(fx * fx + fy * fy)))
        if length < 0.75:
            return radiance
        # a box filter along the flow as a comb of 2^k taps, built by k averaging steps with halving shifts
        k = int(np.clip(np.ceil(np.log2(length)), 1, 6))
        out = radiance
        for i in range(1, k + 1):
            sh = np.float32(0.5**i)
            out = 0.5 * (out + cv2.remap(out, self._uu + sh * fx, self._vv + sh * fy, cv2.INTER_LINEAR,
                                         borderMode=cv2.BORDER_REPLICATE))
        return out

    # -- ground truth helpers --------------------------------------------------------------------------
    def expected_depth(self, world_from_camera, pixels) -> np.ndarray:
        """Analytic z-depth of pixels against the table plane and the brick boxes (slab method; studs
        and the hand ignored): an independent check of the ray caster.

        Args:
            world_from_camera: (4, 4) camera pose, mm.
            pixels: (N, 2) integer pixel coordinates (u, v).

        Returns:
            (N,) float64 z-depth, mm, NaN where nothing is hit.
        """
        pose = check_transform(world_from_camera, name="world_from_camera")
        uv = np.asarray(check_shape(pixels, "N 2", name="pixels"), dtype=np.int64)
        rays = self.camera.pixel_rays(distorted=True)[uv[:, 1], uv[:, 0]]  # camera, z = 1
        d = rays @ pose[:3, :3].T
        o = pose[:3, 3]
        best = np.full(len(d), np.inf)
        with np.errstate(divide="ignore", invalid="ignore"):
            t_tab = (TABLE_Z_MM - o[2]) / d[:, 2]
            xy = o[:2] + t_tab[:, None] * d[:, :2]
            on = (t_tab > 0) & np.all(np.abs(xy) <= self.half_size_mm, axis=1)
            best = np.where(on, t_tab, best)
            for b in self.bricks:
                c, s = math.cos(b.yaw_rad), math.sin(b.yaw_rad)
                ox, oy = o[0] - b.centre_xy_mm[0], o[1] - b.centre_xy_mm[1]
                lo_x, lo_y = c * ox + s * oy, -s * ox + c * oy
                dx, dy = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
                t_near = np.full(len(d), -np.inf)
                t_far = np.full(len(d), np.inf)
                for orig, dirn, lo, hi in ((lo_x, dx, -b.size_mm[0] / 2, b.size_mm[0] / 2),
                                           (lo_y, dy, -b.size_mm[1] / 2, b.size_mm[1] / 2),
                                           (o[2], d[:, 2], b.z_top_mm, b.z_bottom_mm)):
                    t1, t2 = (lo - orig) / dirn, (hi - orig) / dirn
                    t_near = np.maximum(t_near, np.minimum(t1, t2))
                    t_far = np.minimum(t_far, np.maximum(t1, t2))
                ok = (t_near <= t_far) & (t_far > 0) & (t_near > 0)
                best = np.where(ok & (t_near < best), t_near, best)
        return np.where(np.isfinite(best), best, np.nan)

    def to_dict(self) -> dict:
        """JSON-ready description of the scene (camera, style, bricks)."""
        return {
            "seed": self.seed,
            "camera": self.camera.to_dict(),
            "style": self.style.to_dict(),
            "table_z_mm": TABLE_Z_MM,
            "half_size_mm": self.half_size_mm,
            "n_bricks": len(self.bricks),
            "n_studs": self.n_studs,
            "backend": self.backend,
            "bricks": [b.to_dict() for b in self.bricks],
        }

    # -- lifetime ----------------------------------------------------------------------------------------
    def close(self) -> None:
        """Release the backends' threads / GL contexts. Idempotent."""
        for attr in ("_static", "_hand_backend"):
            b = getattr(self, attr, None)
            if b is not None:
                b.close()
                setattr(self, attr, None)

    def __enter__(self) -> "TabletopScene":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# faint skin texture: (kx, ky, kz) rad/mm, phase, amplitude
_SKIN_WAVES = tuple(
    (float(k[0]), float(k[1]), float(k[2]), float(ph), float(a))
    for k, ph, a in zip(
        np.random.default_rng(0x5C1).normal(size=(6, 3)) * np.array([[0.9], [0.7], [1.6], [2.4], [0.5], [3.1]]),
        np.random.default_rng(0x5C2).uniform(0, 2 * np.pi, 6),
        (0.05, 0.04, 0.03, 0.02, 0.05, 0.015),
    )
)




# ------------------------------------------------------------------------------------------ sequence
def render_sequence(world_from_camera, t_s, scenario: str = "normal", out_dir=None, *, seed: int = 0,
                    scene: TabletopScene | None = None, duration_s: float | None = None, motion_blur: bool | None = None,
                    write_truth: bool = False) -> Iterator[TabletopFrame]:
    """Render a run frame by frame (a generator), optionally writing a folder the VO can read.

    Folder layout (with `out_dir`):
        frame_000000.png ...   8-bit RGB images
        camera.json            `CameraModel.to_dict()` (for `endoar slam run --camera camera.json`)
        poses.tum              true world_from_camera per frame: `t x y z qx qy qz qw` (s, mm, quat_xyzw)
        disturbances.json      scenario, seed, intervals, and per frame: t, kind, led intensity, occluded fraction
        depth_000000.png ...   (write_truth) z-depth, uint16, 1 unit = 0.01 mm, 0 = none
        occluder_000000.png .. (write_truth) hand mask, 8-bit, 255 = hand

    Args:
        world_from_camera: (M, 4, 4) camera poses, world = robot base frame at rest, mm (e.g.
            `RobotRun.world_from_camera`); under base-motion the schedule's displacement is applied and the
            displaced poses are written.
        t_s: (M,) frame times, s (e.g. seconds from the run's start).
        scenario: one of `SCENARIOS`.
        out_dir: folder to write, or None (frames are only yielded).
        seed: scene and schedule seed (when `scene` is None; the schedule always uses `seed`).
        scene: a `TabletopScene` to reuse (not closed here).
        duration_s: the schedule's duration (default t_s[-1]: the run's duration when t_s are a `RobotTwin`
            run's camera times from 0).
        motion_blur: override the scene style's motion blur.
        write_truth: also write depth and occluder PNGs.

    Yields:
        TabletopFrame per pose, in order. The files (poses.tum, disturbances.json) are complete once the
        generator is exhausted (or closed).

    Raises:
        ShapeError: poses not (M, 4, 4) or t_s not (M,).
        ValueError: unknown scenario, t_s not increasing.
    """
    poses = check_shape(world_from_camera, "M 4 4", name="world_from_camera")
    times = check_shape(t_s, "M", name="t_s")
    if len(times) != len(poses):
        raise DataError(f"t_s: expected {len(poses)} times (one per pose), got {len(times)}")
    if len(times) > 1 and not np.all(np.diff(times) > 0):
        raise ValueError("t_s: expected strictly increasing times")
    if duration_s is None:
        duration_s = float(times[-1]) if len(times) and times[-1] > 0 else 1.0
    schedule = disturbance_schedule(scenario, duration_s, seed)
    own = scene is None
    if own:
        scene = TabletopScene(seed=seed)
    style = scene.style
    if motion_blur is not None and motion_blur != style.motion_blur:
        from dataclasses import replace

        scene.style = replace(style, motion_blur=bool(motion_blur))
    out = None if out_dir is None else Path(out_dir)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        scene.camera.save_json(out / "camera.json")
    written_t, written_poses, per_frame = [], [], []
    try:
        prev_pose, prev_t = None, None
        for k in range(len(times)):
            frame = scene.render(poses[k], float(times[k]), schedule, frame_index=k,
                                 previous_world_from_camera=prev_pose, previous_t_s=prev_t)
            prev_pose, prev_t = poses[k], float(times[k])
            if out is not None:
                name = f"{k:06d}.png"
                cv2.imwrite(str(out / f"frame_{name}"), np.ascontiguousarray(frame.rgb[..., ::-1]))
                if write_truth:
                    dep = np.where(np.isfinite(frame.depth_mm), np.clip(np.rint(frame.depth_mm * 100.0), 1, 65535), 0)
                    cv2.imwrite(str(out / f"depth_{name}"), dep.astype(np.uint16))
                    cv2.imwrite(str(out / f"occluder_{name}"), frame.occluder_mask.astype(np.uint8) * 255)
                written_t.append(float(times[k]))
                written_poses.append(frame.world_from_camera)
                per_frame.append({"t_s": float(times[k]), "kind": frame.kind, "led_intensity": frame.led_intensity,
                                  "occluded_fraction": frame.occluded_fraction})
            yield frame
    finally:
        if out is not None:
            from endoar.io.text import write_tum

            if written_poses:
                write_tum(out / "poses.tum", np.asarray(written_t), np.stack(written_poses))
            meta = schedule.to_dict()
            meta.update({"camera_rate_hz": scene.style.camera_rate_hz, "frames": per_frame,
                         "depth_png": {"unit_mm": 0.01, "invalid": 0} if write_truth else None})
            (out / "disturbances.json").write_text(json.dumps(meta, indent=1) + "\n")
        scene.style = style
        if own:
            scene.close()
