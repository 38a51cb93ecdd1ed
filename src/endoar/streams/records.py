"""Frozen, timestamped records that flow through the live pipeline (no parallel lists).

Every record carries `t_ns`: acquisition time on the host's monotonic clock (`time.monotonic_ns()`),
and the device's own frame number (and timestamp when it has one).
"""

from __future__ import annotations

import enum
import time
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Mapping

import numpy as np

from endoar.errors import ShapeError
from endoar.geometry.transforms import RIGID_TOLERANCE, rigid_error

__all__ = ["ToolStatus", "ToolPose", "TrackingSample", "VideoFrame", "DepthFrame", "FBGSample", "now_ns"]


def now_ns() -> int:
    """Host monotonic time in ns: the clock of every `t_ns`."""
    return time.monotonic_ns()


class ToolStatus(str, enum.Enum):
    """Per-tool tracking status, as trackers (NDI, PLUS) report it."""

    OK = "OK"
    MISSING = "MISSING"  # not seen / dropout / lost
    OUT_OF_VOLUME = "OUT_OF_VOLUME"  # outside the measurement volume
    DISTORTED = "DISTORTED"  # seen, but the solver residual says the field is disturbed
    INVALID = "INVALID"  # the matrix is not a rigid transform (scaled, sheared, reflected, bad last row)


def _frozen_array(a, shape=None) -> np.ndarray:
    arr = np.array(a, dtype=np.float64, copy=True)
    if shape is not None and arr.shape != shape:
        raise ValueError(f"expected shape {shape}, got {arr.shape}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class ToolPose:
    """One tool's pose in one tracking sample.

    Attributes:
        tracker_from_tool: (4, 4) float64, mm; all-NaN when the tool is MISSING.
        status: ToolStatus; a finite matrix that is not rigid (`rigid_error` > `RIGID_TOLERANCE`) is made INVALID
            whatever the source said.
        quality: solver/tracker error indicator (NDI "RMS error", our EM solver's voltage residual), lower is better; NaN if unknown.
    """

    tracker_from_tool: np.ndarray
    status: ToolStatus = ToolStatus.OK
    quality: float = float("nan")

    def __post_init__(self) -> None:
        object.__setattr__(self, "tracker_from_tool", _frozen_array(self.tracker_from_tool, (4, 4)))
        object.__setattr__(self, "status", ToolStatus(self.status))
        if self.status is ToolStatus.OK and not np.all(np.isfinite(self.tracker_from_tool)):
            object.__setattr__(self, "status", ToolStatus.MISSING)  # a NaN pose is never "OK"
        elif self.status is not ToolStatus.MISSING and np.all(np.isfinite(self.tracker_from_tool)) \
                and rigid_error(self.tracker_from_tool) > RIGID_TOLERANCE:
            object.__setattr__(self, "status", ToolStatus.INVALID)  # one check for every source (IGTL, NDI, files)

    @property
    def ok(self) -> bool:
        return self.status is ToolStatus.OK

    @classmethod
    def missing(cls) -> "ToolPose":
        return cls(np.full((4, 4), np.nan), ToolStatus.MISSING)


@dataclass(frozen=True, eq=False)
class TrackingSample:
    """All tools of one tracker frame.

    Attributes:
        t_ns: host monotonic acquisition time, ns.
        frame_number: the device's frame counter.
        tools: tool name -> ToolPose (read-only mapping).
        device_time_s: the device's own timestamp, s, if it has one.
    """

    t_ns: int
    frame_number: int
    tools: Mapping[str, ToolPose] = field(default_factory=dict)
    device_time_s: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "tools", MappingProxyType(dict(self.tools)))

    def pose(self, tool: str) -> ToolPose:
        """The named tool's pose, or a MISSING pose if the tool is not in this sample."""
        return self.tools.get(tool, ToolPose.missing())


@dataclass(frozen=True, eq=False)
class VideoFrame:
    """One video frame. image: (h, w, 3) uint8 RGB (or (h, w) grey)."""

    t_ns: int
    frame_number: int
    image: np.ndarray
    device_time_s: float | None = None


@dataclass(frozen=True, eq=False)
class DepthFrame:
    """A depth map and the time of the video frame it was computed from.

    depth_mm: (h, w) float32 z-depth, NaN invalid. source_t_ns: the video frame's t_ns.
    """

    t_ns: int
    frame_number: int
    depth_mm: np.ndarray
    source_t_ns: int


@dataclass(frozen=True, eq=False)
class FBGSample:
    """One interrogator reading of all gratings of a fibre.

    Attributes:
        t_ns: host monotonic acquisition time, ns.
        frame_number: the interrogator's sample counter.
        wavelength_pm: (n,) float64 Bragg peak wavelengths, pm; NaN where the peak was lost.
        shift_pm: (n,) float64 shifts from the reference spectrum (the robot at rest, thesis lambda_0), pm; NaN lost.
        device_time_s: the interrogator's own timestamp, s, if any.
    """

    t_ns: int
    frame_number: int
    wavelength_pm: np.ndarray
    shift_pm: np.ndarray
    device_time_s: float | None = None

    def __post_init__(self) -> None:
        for name in ("wavelength_pm", "shift_pm"):
            arr = np.array(getattr(self, name), dtype=np.float64, copy=True).reshape(-1)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        if self.wavelength_pm.shape != self.shift_pm.shape:
            raise ShapeError(f"shift_pm: expected shape {self.wavelength_pm.shape} like wavelength_pm, got {self.shift_pm.shape}")

    @property
    def valid(self) -> np.ndarray:
        """(n,) bool: the grating's peak was found."""
        return np.isfinite(self.shift_pm)

    @property
    def ok(self) -> bool:
        return bool(np.all(self.valid))
