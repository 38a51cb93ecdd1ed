"""Distance from the scope tip or a tracked instrument tip to the critical structures, with warning levels.

Conventional navigation warns when an instrument comes close to a critical structure (carotid
arteries, optic nerves). `GuidanceMonitor` keeps one exact closest-point index per structure mesh
(`registration.surface.MeshIndex`: exact point-triangle distances, not a vertex KD-tree) in the model
frame and answers for a tip in the world frame:

    tip_model = model_from_world @ tip_world,  d = |tip_model - closest point on the structure|

signed negative when the tip is inside the (closed) structure. Levels (configurable,
`GuidanceThresholds`): OK when d > caution_mm (5), CAUTION when danger_mm (2) <= d <= caution_mm,
DANGER when d < danger_mm. The target (e.g. the pituitary) is reported but never warns: approaching
it is the point. Without a valid pose the report says UNKNOWN, never OK.
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
import trimesh

from endoar.checks import check_shape
from endoar.geometry.transforms import check_transform, invert_transform
from endoar.streams.synced import SyncedPose
from endoar.registration.surface import MeshIndex

__all__ = ["WarningLevel", "GuidanceThresholds", "StructureDistance", "GuidanceReport", "GuidanceMonitor"]

logger = logging.getLogger(__name__)


class WarningLevel(str, enum.Enum):
    """Proximity warning, in increasing severity: OK < CAUTION < DANGER; UNKNOWN without a valid pose."""

    OK = "OK"
    CAUTION = "CAUTION"
    DANGER = "DANGER"
    UNKNOWN = "UNKNOWN"

    @property
    def severity(self) -> int:
        return {"OK": 0, "CAUTION": 1, "DANGER": 2, "UNKNOWN": 3}[self.value]


@dataclass(frozen=True)
class GuidanceThresholds:
    """Warning thresholds, mm: DANGER below `danger_mm`, CAUTION up to `caution_mm`, OK beyond."""

    caution_mm: float = 5.0
    danger_mm: float = 2.0

    def __post_init__(self) -> None:
        if not (0 <= self.danger_mm < self.caution_mm):
            raise ValueError(f"thresholds: expected 0 <= danger_mm < caution_mm, got danger_mm={self.danger_mm}, "
                             f"caution_mm={self.caution_mm}")

    def level(self, distance_mm: float) -> WarningLevel:
        if not np.isfinite(distance_mm):
            return WarningLevel.UNKNOWN
        if distance_mm < self.danger_mm:
            return WarningLevel.DANGER
        if distance_mm <= self.caution_mm:
            return WarningLevel.CAUTION
        return WarningLevel.OK


@dataclass(frozen=True, eq=False)
class StructureDistance:
    """Distance of a tip to one structure.

    Attributes:
        name: structure name.
        distance_mm: signed distance to its surface, mm (negative inside).
        closest_world: (3,) float64 closest surface point, mm, world frame.
        level: WarningLevel (the target's is always OK).
        critical: whether the structure is one that warns.
    """

    name: str
    distance_mm: float
    closest_world: np.ndarray
    level: WarningLevel
    critical: bool = True

    def to_dict(self) -> dict:
        return {"name": self.name, "distance_mm": float(self.distance_mm), "closest_world": self.closest_world.tolist(),
                "level": self.level.value, "critical": bool(self.critical)}


@dataclass(frozen=True, eq=False)
class GuidanceReport:
    """Proximity of a tip to every structure at one time.

    Attributes:
        t_ns: time of the pose, host monotonic ns.
        source: what the tip is ("scope" camera centre, "pointer", ...).
        tip_world: (3,) tip position, mm, world frame (NaN when the pose was not valid).
        distances: one StructureDistance per structure, nearest first.
        level: the most severe level over the critical structures (UNKNOWN without a valid pose).
        nearest: name of the nearest critical structure (None if none / no pose).
        nearest_mm: its signed distance, mm (inf if none).
        pose_status: the SyncStatus value of the pose used ("OK" for a plain position).
        message: one line for a HUD.
    """

    t_ns: int
    source: str
    tip_world: np.ndarray
    distances: tuple[StructureDistance, ...]
    level: WarningLevel
    nearest: str | None
    nearest_mm: float
    pose_status: str = "OK"
    message: str = ""

    def distance(self, name: str) -> float:
        """Signed distance to the named structure, mm (KeyError if unknown)."""
        for d in self.distances:
            if d.name == name:
                return d.distance_mm
        raise KeyError(f"name: no structure {name!r} in the report (have {[d.name for d in self.distances]})")

    def to_dict(self) -> dict:
        return {
            "t_ns": int(self.t_ns),
            "source": self.source,
            "tip_world": self.tip_world.tolist() if np.all(np.isfinite(self.tip_world)) else None,
            "distances": [d.to_dict() for d in self.distances],
            "level": self.level.value,
            "nearest": self.nearest,
            "nearest_mm": float(self.nearest_mm) if np.isfinite(self.nearest_mm) else None,
            "pose_status": self.pose_status,
            "message": self.message,
        }


class GuidanceMonitor:
    """Exact tip-to-structure distances and warning levels.

    Args:
        structures: name -> closed trimesh (outward normals), mm, model frame; or an Anatomy (its
            `structures`).
        world_from_model: (4, 4) registration of the model into the world (tracker) frame, mm;
            identity by default.
        thresholds: GuidanceThresholds.
        targets: names that are reported but never warn (default ("target",)); a name also covers
            "<name>_<anything>" (a plan's further targets, `plan_anatomy`).
    """

    def __init__(self, structures, world_from_model=None, thresholds: GuidanceThresholds = GuidanceThresholds(),
                 targets: Sequence[str] = ("target",)) -> None:
        meshes: Mapping[str, trimesh.Trimesh] = getattr(structures, "structures", structures)
        if not meshes:
            raise ValueError("structures: expected at least one structure mesh, got none")
        self.thresholds = thresholds
        self.targets = tuple(targets)
        self.world_from_model = np.eye(4) if world_from_model is None else \
            check_transform(world_from_model, "world_from_model").copy()
        self.model_from_world = invert_transform(self.world_from_model)
        self._meshes = dict(meshes)
        self._index = {name: MeshIndex(m) for name, m in self._meshes.items()}

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self._meshes)

    def _inside(self, name: str, p_model: np.ndarray, closest: np.ndarray, face: int) -> bool:
        mesh = self._meshes[name]
        if mesh.is_watertight:
            return bool(mesh.contains(p_model[None])[0])
        return float(np.dot(self._index[name].face_normals[face], p_model - closest)) < 0.0

    def evaluate(self, tip_world, t_ns: int = 0, source: str = "scope", pose_status: str = "OK") -> GuidanceReport:
        """Distances from a tip position to every structure.

        Args:
            tip_world: (3,) float64, mm, world frame.
            t_ns: time stamp for the report.
            source: label of the tip.
            pose_status: carried into the report.
        """
        tip = check_shape(tip_world, "3", name="tip_world")
        p_model = self.model_from_world[:3, :3] @ tip + self.model_from_world[:3, 3]
        out = []
        for name, index in self._index.items():
            cp, d, f = index.closest(p_model[None])
            dist = float(d[0])
            if self._inside(name, p_model, cp[0], int(f[0])):
                dist = -dist
            critical = not any(name == t or name.startswith(t + "_") for t in self.targets)
            level = self.thresholds.level(dist) if critical else WarningLevel.OK
            closest_w = self.world_from_model[:3, :3] @ cp[0] + self.world_from_model[:3, 3]
            out.append(StructureDistance(name, dist, closest_w, level, critical))
        out.sort(key=lambda s: s.distance_mm)
        crit = [s for s in out if s.critical]
        level = max((s.level for s in crit), key=lambda lv: lv.severity, default=WarningLevel.OK)
        nearest = crit[0] if crit else None
        if nearest is None:
            msg = f"{source}: no critical structures"
        else:
            msg = f"{source}: {level.value} {nearest.name} {nearest.distance_mm:.1f} mm"
        return GuidanceReport(int(t_ns), source, tip.copy(), tuple(out), level,
                              nearest.name if nearest else None, nearest.distance_mm if nearest else float("inf"),
                              pose_status, msg)

    def evaluate_pose(self, pose: SyncedPose, tool_from_tip=None, source: str | None = None) -> GuidanceReport:
        """Distances from a tracked tool's tip (the camera centre of a camera pose by default).

        Args:
            pose: SyncedPose of the tool (world_from_camera for the scope).
            tool_from_tip: (4, 4) tip frame in the tool frame (a pivot-calibrated pointer tip);
                identity: the tool origin (the camera's optical centre).
            source: label (default the pose's tool name).

        Returns:
            A report; level UNKNOWN and no distances when the pose is not OK (never a silent OK).
        """
        label = source or pose.tool
        if not pose.ok:
            return GuidanceReport(pose.t_ns, label, np.full(3, np.nan), (), WarningLevel.UNKNOWN, None,
                                  float("inf"), pose.status.value,
                                  f"{label}: tracking {pose.status.value}, no proximity check")
        m = np.asarray(pose.world_from_tool)
        if tool_from_tip is not None:
            m = m @ check_transform(tool_from_tip, "tool_from_tip")
        return self.evaluate(m[:3, 3], pose.t_ns, label, pose.status.value)
