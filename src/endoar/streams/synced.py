"""A tool's pose looked up at a frame time, with its validity (`SyncedPose`): the value the pose sync
(`pipeline.sync.PoseBuffer`) hands to AR and the overlay. Status semantics: `pipeline/sync.py`."""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from endoar.checks import check_shape
from endoar.geometry.transforms import check_transform

__all__ = ["SyncStatus", "SyncedPose"]


class SyncStatus(str, enum.Enum):
    """Validity of a pose looked up at a frame time (module docstring)."""

    OK = "OK"
    STALE = "STALE"
    INVALID = "INVALID"
    MISSING = "MISSING"


def _frozen(a: np.ndarray) -> np.ndarray:
    arr = np.array(a, dtype=np.float64, copy=True)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class SyncedPose:
    """A tool's pose at a query time, with its validity.

    Attributes:
        tool: tool name.
        t_ns: query (frame acquisition) time, host monotonic ns.
        world_from_tool: (4, 4) float64, mm; NaN when INVALID / MISSING. Read-only.
        status: SyncStatus.
        age_ms: time between the query and the nearest OK sample (measurement times), ms; inf if none.
        flags: why the status is what it is (module docstring); empty for a plain interpolation.
        quality: the tracker's quality indicator of the nearest sample (lower is better), NaN if unknown.
        latency_ns: the latency that was compensated, ns.
    """

    tool: str
    t_ns: int
    world_from_tool: np.ndarray
    status: SyncStatus
    age_ms: float
    flags: tuple[str, ...] = ()
    quality: float = float("nan")
    latency_ns: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "world_from_tool", _frozen(check_shape(self.world_from_tool, "4 4",
                                                                         name="world_from_tool", finite=False)))
        object.__setattr__(self, "status", SyncStatus(self.status))
        object.__setattr__(self, "flags", tuple(str(f) for f in self.flags))

    @property
    def ok(self) -> bool:
        """True only for a current, tracker-approved pose (status OK)."""
        return self.status is SyncStatus.OK

    @classmethod
    def fixed(cls, world_from_tool, tool: str = "camera", t_ns: int = 0) -> "SyncedPose":
        """An OK pose from a known transform (tests, scripted scenes, ground truth)."""
        return cls(tool=tool, t_ns=int(t_ns), world_from_tool=check_transform(world_from_tool, "world_from_tool"),
                   status=SyncStatus.OK, age_ms=0.0)

    def compose(self, tool_from_other, name: str | None = None) -> "SyncedPose":
        """The same lookup for a frame rigidly attached to the tool: world_from_other = world_from_tool @ tool_from_other.

        Args:
            tool_from_other: (4, 4) float64, mm (e.g. `sensor_from_camera`, the hand-eye inverse).
            name: the new pose's name (default "<tool>*").
        """
        t = check_transform(tool_from_other, "tool_from_other")
        return SyncedPose(tool=name or f"{self.tool}*", t_ns=self.t_ns, world_from_tool=self.world_from_tool @ t,
                          status=self.status, age_ms=self.age_ms, flags=self.flags, quality=self.quality,
                          latency_ns=self.latency_ns)

    def to_dict(self) -> dict:
        """JSON-ready: lists and floats (NaN / inf become None)."""
        m = self.world_from_tool
        return {
            "tool": self.tool,
            "t_ns": int(self.t_ns),
            "world_from_tool": m.tolist() if np.all(np.isfinite(m)) else None,
            "status": self.status.value,
            "age_ms": float(self.age_ms) if np.isfinite(self.age_ms) else None,
            "flags": list(self.flags),
            "quality": float(self.quality) if np.isfinite(self.quality) else None,
            "latency_ns": int(self.latency_ns),
        }
