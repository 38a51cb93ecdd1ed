"""Plain-text pose and point formats used by trackers and peers.

- 4x4 pose files: one homogeneous matrix per file, whitespace separated (scikit-surgery, PLUS exports), mm.
  A directory is read sorted by file name.
- TUM trajectories: one pose per line `t x y z qx qy qz qw` (quat_xyzw, scalar last), '#' comments.
  Translations are in mm in endoar's files (TUM's own benchmark uses m: convert at the boundary).
- Point sets: N x 3 text, mm.
- ITK transform files (`.tfm`, "#Insight Transform File V1.0", AffineTransform_double_3_3), as 3D Slicer loads
  them: ITK stores the *resampling* transform (from the fixed space to the moving one), in LPS; Slicer makes a
  linear transform node whose to-parent transform is its inverse (and converts LPS <-> RAS itself).
  `write_itk_transform(path, parent_from_child)` therefore writes `child_from_parent`: loaded in Slicer, the node
  moves data in the child's coordinates into the parent's (e.g. tracker -> patient).

Bad files raise `DataError` quoting the path and what is wrong. Non-finite poses are kept by
`read_pose_files(..., allow_nan=True)` so that a tracker's "lost" sample can be flagged, not crash.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from endoar.errors import DataError
from endoar.geometry.transforms import quat_xyzw_from_transform, transform_from_quat_xyzw

logger = logging.getLogger(__name__)

__all__ = ["read_matrix_file", "read_pose_files", "read_tum", "write_tum", "read_points", "read_poses", "write_matrix",
           "write_itk_transform", "read_itk_transform"]


def _load_text(path: Path) -> np.ndarray:
    if not path.is_file():
        raise DataError(f"{path}: file not found")
    try:
        return np.loadtxt(path, dtype=np.float64, comments="#", ndmin=2)
    except ValueError as exc:
        raise DataError(f"{path}: not a numeric text table ({exc})") from None


def read_matrix_file(path, shape=(4, 4), allow_nan: bool = False) -> np.ndarray:
    """Read one whitespace-separated matrix of the given shape."""
    path = Path(path)
    arr = _load_text(path)
    if arr.size != int(np.prod(shape)):
        raise DataError(f"{path}: expected {shape[0]}x{shape[1]} numbers, got {arr.shape[0]}x{arr.shape[1]}")
    arr = arr.reshape(shape)
    if not allow_nan and not np.all(np.isfinite(arr)):
        raise DataError(f"{path}: contains NaN or inf (a lost tracking sample?)")
    return arr


def _expand(paths: Iterable) -> list[Path]:
    out: list[Path] = []
    for p in paths:
        p = Path(p)
        if p.is_dir():
            files = sorted(f for f in p.iterdir() if f.is_file() and not f.name.startswith("."))
            if not files:
                raise DataError(f"{p}: directory holds no pose files")
            out.extend(files)
        elif p.is_file():
            out.append(p)
        else:
            raise DataError(f"{p}: no such file or directory")
    return out


def read_pose_files(paths: Sequence, allow_nan: bool = False) -> np.ndarray:
    """Read 4x4 pose files (or directories of them, sorted by name) into (N, 4, 4)."""
    files = _expand(paths)
    return np.stack([read_matrix_file(f, allow_nan=allow_nan) for f in files])


def read_tum(path, allow_nan: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory.

    Returns:
        times_s: (N,) float64, s.
        poses: (N, 4, 4) float64, translation in the file's unit (mm for endoar files).
    """
    path = Path(path)
    arr = _load_text(path)
    if arr.shape[1] != 8:
        raise DataError(f"{path}: TUM lines need 8 columns 't x y z qx qy qz qw', got {arr.shape[1]}")
    if not allow_nan and not np.all(np.isfinite(arr)):
        raise DataError(f"{path}: contains NaN or inf")
    norms = np.linalg.norm(arr[:, 4:8], axis=1)
    if np.any(norms < 1e-9):
        raise DataError(f"{path}: line {int(np.argmin(norms)) + 1} has a zero quaternion")
    return arr[:, 0].copy(), transform_from_quat_xyzw(arr[:, 4:8], arr[:, 1:4])


def write_tum(path, times_s, poses) -> None:
    """Write (N,) times and (N, 4, 4) poses as a TUM trajectory (quat_xyzw, scalar last)."""
    poses = np.asarray(poses, dtype=np.float64)
    q = quat_xyzw_from_transform(poses)
    rows = np.column_stack([np.asarray(times_s, dtype=np.float64), poses[:, :3, 3], q])
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, rows, fmt="%.9f", header="t x y z qx qy qz qw  (mm, quat_xyzw)")


def write_matrix(path, matrix) -> None:
    """Write one matrix as whitespace-separated text."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, np.asarray(matrix, dtype=np.float64), fmt="%.10g")


def read_poses(paths: Sequence, allow_nan: bool = False) -> tuple[np.ndarray | None, np.ndarray]:
    """Read poses from a TUM file (one path ending .tum/.txt with 8 columns) or 4x4 files/directories.

    Returns:
        (times_s or None, poses (N, 4, 4)).
    """
    paths = [Path(p) for p in paths]
    if len(paths) == 1 and paths[0].is_file():
        arr = _load_text(paths[0])
        if arr.shape[1] == 8:
            return read_tum(paths[0], allow_nan=allow_nan)
    return None, read_pose_files(paths, allow_nan=allow_nan)


def read_points(path, allow_nan: bool = False) -> np.ndarray:
    """Read an N x 3 point set in mm."""
    path = Path(path)
    arr = _load_text(path)
    if arr.shape[1] != 3:
        raise DataError(f"{path}: expected N x 3 points, got {arr.shape[0]} x {arr.shape[1]}")
    if not allow_nan and not np.all(np.isfinite(arr)):
        raise DataError(f"{path}: contains NaN or inf")
    return arr


_ITK_HEADER = "#Insight Transform File V1.0"


def write_itk_transform(path, parent_from_child) -> Path:
    """Write a rigid `parent_from_child` (4, 4, LPS mm) as an ITK `.tfm` that 3D Slicer loads as the linear
    transform node child -> parent (module docstring: the file holds the inverse)."""
    from endoar.geometry.transforms import check_transform, invert_transform

    m = invert_transform(check_transform(parent_from_child, "parent_from_child"))
    params = " ".join(repr(float(v)) for v in [*m[:3, :3].ravel(), *m[:3, 3]])
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(f"{_ITK_HEADER}\n#Transform 0\nTransform: AffineTransform_double_3_3\nParameters: {params}\n"
                    "FixedParameters: 0 0 0\n", encoding="ascii")
    return path


def read_itk_transform(path) -> np.ndarray:
    """Read a `.tfm` written by `write_itk_transform` (or ITK / Slicer: one affine, fixed centre) and return the
    to-parent `parent_from_child` (4, 4, LPS mm) Slicer would show."""
    from endoar.errors import FrameError
    from endoar.geometry.transforms import check_transform, invert_transform

    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: file not found")
    lines = [ln.strip() for ln in path.read_text(encoding="ascii", errors="replace").splitlines()]
    if not lines or lines[0] != _ITK_HEADER:
        raise DataError(f"{path}: not an ITK transform file (expected {_ITK_HEADER!r})")
    fields = dict(ln.split(":", 1) for ln in lines if ":" in ln and not ln.startswith("#"))
    kind = fields.get("Transform", "").strip()
    if not kind.startswith(("AffineTransform_", "MatrixOffsetTransformBase_")) or not kind.endswith("_3_3"):
        raise DataError(f"{path}: expected a 3-D AffineTransform, got {kind!r}")
    try:
        p = np.array(fields["Parameters"].split(), dtype=np.float64)
        c = np.array(fields.get("FixedParameters", "0 0 0").split(), dtype=np.float64)
    except (KeyError, ValueError) as exc:
        raise DataError(f"{path}: malformed Parameters / FixedParameters ({exc})") from None
    if p.shape != (12,) or c.shape != (3,) or not np.all(np.isfinite(p)):
        raise DataError(f"{path}: expected 12 finite parameters and a 3-D centre")
    m = np.eye(4)
    m[:3, :3] = p[:9].reshape(3, 3)
    m[:3, 3] = p[9:] + c - m[:3, :3] @ c  # ITK: y = A (x - c) + t + c
    try:
        return invert_transform(check_transform(m, "transform"))
    except FrameError as exc:
        raise DataError(f"{path}: not a rigid transform ({exc})") from None
