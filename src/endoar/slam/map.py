"""The local map of the odometry: keyframes with their observations, and triangulated points.

Ids: a point has the id of the feature track it came from (`frontend`), so a track that is still alive
gives its 2-D-3-D correspondence without any search. Coordinates: points in the segment's world frame
(the first keyframe's camera frame), map units (arbitrary for monocular odometry unless a baseline
length was given); keyframe observations are undistorted working-image pixels (ideal pinhole).
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

__all__ = ["Keyframe", "LocalMap"]

logger = logging.getLogger(__name__)


@dataclasses.dataclass
class Keyframe:
    """One keyframe (mutable while it is in the bundle window).

    Attributes:
        frame_index: index of the frame in the stream.
        camera_from_world: (4, 4) pose, map units.
        ids: (n,) int64 track ids observed.
        uv: (n, 2) float64 undistorted working px of those tracks.
        uv_distorted: (n, 2) the same observations in the (distorted) working image, px.
        gray: the working image, kept while the keyframe is recent (relocalisation re-tracks from it).
    """

    frame_index: int
    camera_from_world: np.ndarray
    ids: np.ndarray
    uv: np.ndarray
    uv_distorted: np.ndarray | None = None
    gray: np.ndarray | None = None

    def lookup(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(found (k,) bool, uv (k, 2)) of the given ids in this keyframe (NaN where not observed)."""
        ids = np.asarray(ids, dtype=np.int64)
        uv = np.full((len(ids), 2), np.nan)
        if len(self.ids) == 0 or len(ids) == 0:
            return np.zeros(len(ids), bool), uv
        order = np.argsort(self.ids)
        sorted_ids = self.ids[order]
        pos = np.clip(np.searchsorted(sorted_ids, ids), 0, len(sorted_ids) - 1)
        found = sorted_ids[pos] == ids
        uv[found] = self.uv[order[pos[found]]]
        return found, uv


class LocalMap:
    """Points (id -> xyz), their ORB descriptors for relocalisation, and the keyframe list."""

    def __init__(self, max_points: int = 5000):
        self.max_points = int(max_points)
        self.points: dict[int, np.ndarray] = {}
        self.descriptors: dict[int, np.ndarray] = {}
        self.keyframes: list[Keyframe] = []

    def __len__(self) -> int:
        return len(self.points)

    def has(self, ids: np.ndarray) -> np.ndarray:
        pts = self.points
        return np.fromiter((int(i) in pts for i in ids), dtype=bool, count=len(ids))

    def xyz(self, ids: np.ndarray) -> np.ndarray:
        """(k, 3) coordinates of ids that are all in the map."""
        if len(ids) == 0:
            return np.zeros((0, 3))
        return np.stack([self.points[int(i)] for i in ids])

    def add_points(self, ids: np.ndarray, xyz: np.ndarray) -> None:
        for i, p in zip(ids, xyz):
            self.points[int(i)] = np.asarray(p, dtype=np.float64)
        if len(self.points) > self.max_points:  # forget the oldest points (dicts keep insertion order)
            for i in list(self.points)[: len(self.points) - self.max_points]:
                self.remove(i)

    def remove(self, i: int) -> None:
        self.points.pop(int(i), None)
        self.descriptors.pop(int(i), None)

    def set_descriptors(self, ids: np.ndarray, desc: np.ndarray) -> None:
        for i, d in zip(ids, desc):
            if int(i) in self.points:
                self.descriptors[int(i)] = d

    def descriptor_table(self) -> tuple[np.ndarray, np.ndarray]:
        """(ids (k,), descriptors (k, 32) uint8) of the points that have one."""
        if not self.descriptors:
            return np.zeros(0, np.int64), np.zeros((0, 32), np.uint8)
        ids = np.fromiter(self.descriptors.keys(), dtype=np.int64, count=len(self.descriptors))
        return ids, np.stack(list(self.descriptors.values()))
