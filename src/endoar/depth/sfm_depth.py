"""Sparse ground-truth depth of real endoscopy frames from their structure-from-motion reconstruction.

The real sinus clip in `../shared/data/EndoscopyDepthEstimation-Pytorch/` (JHU, 35 frames) has no dense depth, but
its SfM reconstruction does: 570 points (`structure.ply`), the views that see each (`view_indexes_per_point`) and the
camera poses (`motion.yaml`, read by `endoar.slam.evaluate.load_sinus_sfm`). Each point projected into each view that
sees it gives that pixel's z-depth, in the reconstruction's own (arbitrary) unit: only scale-free scores mean
anything (per-image median scaling, `--alignment median`).

`write_sfm_eval_set(segment, out, size)` writes the folder `endoar depth eval` reads: every view cropped to the
square around its circular field of view (as `endoar.depth.data.load_real_frame` crops real frames for the nets),
resized to `size`; the points moved with the crop (nearest pixel; where two land on one pixel the nearer wins):

    rgb/<frame>.png     the cropped frame
    depth/<frame>.npy   (h, w) float32 z-depth, SfM units, NaN where no point
    mask.png            the field of view (255 inside)
    camera.json         the intrinsics of the cropped, resized view
    sfm_set.json        format "endoar.sfm_depth_set/1", source, unit "sfm (scale-free)", points per frame
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from endoar.errors import DataError

__all__ = ["read_sfm_points", "sfm_depth_frames", "write_sfm_eval_set", "SFM_SET_FORMAT"]

logger = logging.getLogger(__name__)

SFM_SET_FORMAT = "endoar.sfm_depth_set/1"


def read_sfm_points(segment) -> tuple[np.ndarray, list[list[int]]]:
    """(P, 3) points of `structure.ply` (ASCII, vertex x y z first) and, per point, the frame numbers that see it
    (`view_indexes_per_point`: lists separated by -1)."""
    root = Path(segment)
    ply, views_file = root / "structure.ply", root / "view_indexes_per_point"
    for f in (ply, views_file):
        if not f.is_file():
            raise DataError(f"{root}: missing {f.name} (expected an EndoscopyDepthEstimation-Pytorch segment folder)")
    lines = ply.read_text(encoding="ascii", errors="replace").splitlines()
    try:
        n = next(int(line.split()[2]) for line in lines if line.startswith("element vertex"))
        start = lines.index("end_header") + 1
        points = np.array([[float(v) for v in line.split()[:3]] for line in lines[start:start + n]])
    except (StopIteration, ValueError, IndexError) as exc:
        raise DataError(f"{ply}: not an ASCII PLY with vertices ({exc})") from None
    if points.shape != (n, 3) or not np.all(np.isfinite(points)):
        raise DataError(f"{ply}: expected {n} finite vertices")
    try:
        tokens = [int(v) for v in views_file.read_text().split()]
    except ValueError as exc:
        raise DataError(f"{views_file}: not integers ({exc})") from None
    views: list[list[int]] = []
    current: list[int] | None = None
    for v in tokens:
        if v == -1:
            if current is not None:
                views.append(current)
            current = []
        else:
            current = [v] if current is None else current + [v]
    if current is not None:
        views.append(current)
    if len(views) != n:
        raise DataError(f"{views_file}: {len(views)} view lists for {n} points")
    return points, views


def sfm_depth_frames(segment, size=(256, 256)):
    """Yield (frame number, rgb (h, w, 3) uint8, depth (h, w) float32 NaN-sparse, mask (h, w) bool, K (3, 3)) per
    view of the segment, cropped and resized as the module docstring says."""
    import cv2

    from endoar.depth.data import field_of_view_square
    from endoar.slam.evaluate import load_sinus_sfm

    seq = load_sinus_sfm(segment)
    points, views = read_sfm_points(segment)
    w, h = (int(v) for v in size)
    fov = (seq.mask > 0) if seq.mask is not None else None
    seen: dict[int, list[int]] = {}
    for p, vs in enumerate(views):
        for v in vs:
            seen.setdefault(int(v), []).append(p)
    for i, (frame, path) in enumerate(zip(seq.frame_numbers, seq.image_paths)):
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise DataError(f"{path}: unreadable image")
        rgb = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        m = fov if fov is not None else rgb.max(axis=2) > 12
        x0, y0, side = field_of_view_square(m, path)
        s = w / side, h / side
        affine = np.array([[s[0], 0.0, -x0 * s[0]], [0.0, s[1], -y0 * s[1]]])
        crop = cv2.warpAffine(np.where(m[..., None], rgb, 0).astype(np.uint8), affine, (w, h),
                              flags=cv2.INTER_AREA, borderValue=0)
        crop_mask = cv2.warpAffine(m.astype(np.float32), affine, (w, h), flags=cv2.INTER_LINEAR) > 0.5
        depth = np.full((h, w), np.nan, dtype=np.float32)
        idx = seen.get(int(frame), [])
        if idx:
            cam_from_world = np.linalg.inv(seq.world_from_camera[i])
            pc = points[idx] @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
            pc = pc[pc[:, 2] > 0]
            uv = seq.camera.project(pc)
            u = np.floor(uv[:, 0] * s[0] - x0 * s[0]).astype(int)
            v = np.floor(uv[:, 1] * s[1] - y0 * s[1]).astype(int)
            ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
            for uu, vv, z in sorted(zip(u[ok], v[ok], pc[ok, 2]), key=lambda t: -t[2]):  # nearer last: it wins
                depth[vv, uu] = z
        k = seq.camera.K.copy()
        k[0, 0], k[1, 1] = k[0, 0] * s[0], k[1, 1] * s[1]
        k[0, 2], k[1, 2] = (k[0, 2] - x0) * s[0], (k[1, 2] - y0) * s[1]
        yield int(frame), crop, depth, crop_mask, k


def write_sfm_eval_set(segment, out, size=(256, 256)) -> dict:
    """Write the evaluation folder of the module docstring; returns sfm_set.json's content."""
    import cv2

    from endoar.geometry.camera import CameraModel

    root = Path(out)
    if (root / "index.json").exists():
        raise DataError(f"{root}: holds a twin dataset (index.json); choose another folder")
    (root / "rgb").mkdir(parents=True, exist_ok=True)
    (root / "depth").mkdir(parents=True, exist_ok=True)
    counts, union_mask, k_last = {}, None, None
    for frame, rgb, depth, mask, k in sfm_depth_frames(segment, size):
        name = f"{frame:08d}"
        cv2.imwrite(str(root / "rgb" / f"{name}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        np.save(root / "depth" / f"{name}.npy", depth)
        counts[name] = int(np.isfinite(depth).sum())
        union_mask = mask if union_mask is None else union_mask & mask  # one field stop: the same in every view
        k_last = k
    if not counts:
        raise DataError(f"{segment}: no views")
    cv2.imwrite(str(root / "mask.png"), (union_mask * 255).astype(np.uint8))
    CameraModel(K=k_last, image_size=tuple(int(v) for v in size)).save_json(root / "camera.json")
    doc = {"format": SFM_SET_FORMAT, "source": str(segment), "unit": "sfm (scale-free: use median alignment)",
           "size": [int(size[0]), int(size[1])], "frames": len(counts), "points_per_frame": counts,
           "points_total": int(sum(counts.values()))}
    (root / "sfm_set.json").write_text(json.dumps(doc, indent=2) + "\n")
    logger.info("SfM depth set: %d frames, %d depth points in %s", len(counts), doc["points_total"], root)
    return doc
