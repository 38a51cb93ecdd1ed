"""Convert tracking recordings between MCAP, PLUS sequence files (.igs.mha / .igs.nrrd) and TUM trajectories.

Formats by suffix: `.mcap`; `.mha` / `.mhd` (MetaImage PLUS sequence); `.nrrd` / `.nhdr` (NRRD PLUS sequence);
`.tum` / `.txt` (TUM: `t x y z qx qy qz qw` per line, mm, quat_xyzw).

What travels:
- MCAP: the `/tracking` topic (all tools, status, quality, frame numbers, t_ns exactly); PLUS images become
  `/video` frames (PNG, lossless) when converting PLUS -> MCAP. MCAP -> PLUS carries tracking only.
- PLUS: every tool as `<Tool>To<reference>Transform` (reference default "Tracker"); reading with `reference`
  keeps only the transforms to that frame and names tools without the suffix.
- TUM holds one tool and no status: pass `tool` (or the input must hold exactly one); samples where that tool
  is not OK are left out. TUM stores 9 decimals of seconds and mm and a quaternion: a TUM round trip is
  exact to ~1e-9 mm / 1e-9 rad, not bit-exact. Tools read from TUM are named `tool` (or the given name).

Non-rigid poses: every pose read from PLUS and MCAP goes through `ToolPose`, whose one rigid check
(`endoar.geometry.transforms.rigid_error` > `RIGID_TOLERANCE`: rotation not orthonormal, det not +1, last row
not 0 0 0 1) flags it INVALID. `convert` refuses an input holding any INVALID pose of the tools it would write
(DataError, CLI exit 2) rather than write a TUM quaternion that drops the scale, or pass the matrix on.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from endoar.errors import DataError
from endoar.geometry.transforms import RIGID_TOLERANCE, rigid_error
from endoar.io.plus import read_plus, write_plus
from endoar.io.text import read_tum, write_tum
from endoar.streams.records import ToolPose, ToolStatus, TrackingSample

logger = logging.getLogger(__name__)

__all__ = ["ConversionResult", "convert", "read_tracking_any", "write_tracking_any", "tracking_format", "refuse_invalid"]

_DEFAULT_TUM_TOOL = "tool"


@dataclass(frozen=True)
class ConversionResult:
    """What `convert` did."""

    in_path: str
    out_path: str
    in_format: str
    out_format: str
    n_samples: int  # samples read
    n_written: int  # samples (TUM: poses) written
    tools: tuple[str, ...]  # tools written

    def to_dict(self) -> dict:
        return {
            "in_path": self.in_path,
            "out_path": self.out_path,
            "in_format": self.in_format,
            "out_format": self.out_format,
            "n_samples": self.n_samples,
            "n_written": self.n_written,
            "tools": list(self.tools),
        }


def tracking_format(path) -> str:
    """'mcap', 'mha', 'nrrd' or 'tum' from the file name; DataError for anything else."""
    name = Path(path).name.lower()
    if name.endswith(".mcap"):
        return "mcap"
    if name.endswith((".mha", ".mhd")):
        return "mha"
    if name.endswith((".nrrd", ".nhdr")):
        return "nrrd"
    if name.endswith((".tum", ".txt")):
        return "tum"
    raise DataError(f"{path}: unknown tracking file type (expected .mcap, .igs.mha, .igs.nrrd, .tum or .txt)")


def _tool_names(samples: Sequence[TrackingSample]) -> list[str]:
    names: dict[str, None] = {}
    for s in samples:
        names.update(dict.fromkeys(s.tools))
    return list(names)


def _only_tool(samples: Sequence[TrackingSample], tool: str | None, what: str) -> str:
    names = _tool_names(samples)
    if tool is not None:
        if tool not in names:
            raise DataError(f"tool: {tool!r} is not in {what}; tools: {names}")
        return tool
    if len(names) != 1:
        raise DataError(f"tool: {what} holds {len(names)} tools {names}; TUM holds one, pass tool=")
    return names[0]


def _select(samples: list[TrackingSample], tool: str | None, what: str) -> list[TrackingSample]:
    if tool is None:
        return samples
    _only_tool(samples, tool, what)
    return [TrackingSample(s.t_ns, s.frame_number, {tool: s.pose(tool)}, s.device_time_s) for s in samples]


def refuse_invalid(samples: Sequence[TrackingSample], what: str, tool: str | None = None) -> None:
    """DataError if any pose (of `tool`, or of every tool) is INVALID: a non-rigid matrix in the file.

    The message gives how many samples are affected and the first one (frame, tool, rigid error).
    """
    n_bad, first = 0, None
    for i, s in enumerate(samples):
        bad = [(name, p) for name, p in s.tools.items()
               if p.status is ToolStatus.INVALID and (tool is None or name == tool)]
        if bad:
            n_bad += 1
            if first is None:
                first = (i, s.frame_number, bad[0][0], rigid_error(bad[0][1].tracker_from_tool))
    if n_bad:
        i, fn, name, err = first
        raise DataError(f"{what}: {n_bad} of {len(samples)} samples hold a non-rigid pose (INVALID; first: sample "
                        f"{i}, frame {fn}, tool {name!r}, rigid error {err:.3g} > {RIGID_TOLERANCE:g}); "
                        f"convert refuses non-rigid input")


def read_tracking_any(path, *, tool: str | None = None, reference: str | None = None,
                      topic: str = "/tracking") -> list[TrackingSample]:
    """Read TrackingSamples from MCAP, a PLUS sequence file or a TUM trajectory, chosen by suffix.

    Args:
        path: .mcap / .igs.mha / .igs.nrrd / .tum / .txt.
        tool: keep only this tool (TUM: the name given to its one tool, default "tool").
        reference: PLUS only: keep transforms `<X>To<reference>`, tools named `X`.
        topic: MCAP topic of the tracking samples.

    Raises:
        DataError: unknown suffix, unreadable file, `tool` not present, `reference` given for a non-PLUS file.
    """
    fmt = tracking_format(path)
    if reference is not None and fmt not in ("mha", "nrrd"):
        raise DataError(f"reference: only applies to PLUS sequence files, not {fmt} ({path})")
    if fmt == "mcap":
        from endoar.io.mcap import read_tracking

        return _select(read_tracking(path, topic), tool, str(path))
    if fmt in ("mha", "nrrd"):
        return _select(list(read_plus(path, reference).samples), tool, str(path))
    times, poses = read_tum(path)
    name = tool or _DEFAULT_TUM_TOOL
    return [TrackingSample(int(round(t * 1e9)), i, {name: ToolPose(p)}) for i, (t, p) in enumerate(zip(times, poses))]


def write_tracking_any(path, samples: Sequence[TrackingSample], *, tool: str | None = None,
                       reference: str | None = None, overwrite: bool = False, video=None) -> tuple[int, tuple[str, ...]]:
    """Write TrackingSamples as MCAP, PLUS or TUM (by suffix). Returns (samples written, tools written).

    Args:
        path: output file.
        samples: the samples.
        tool: TUM: which tool (default: the only one); MCAP/PLUS: keep only this tool.
        reference: PLUS: frame name appended to plain tool names (default "Tracker").
        overwrite: replace an existing file.
        video: MCAP only: VideoFrames to record alongside.

    Raises:
        DataError: unknown suffix, existing file, no samples, TUM with several tools and no `tool`, no valid pose.
    """
    path = Path(path)
    fmt = tracking_format(path)
    samples = list(samples)
    if not samples:
        raise DataError("samples: nothing to write (no tracking samples)")
    if path.exists() and not overwrite:
        raise DataError(f"{path}: already exists (pass overwrite=True to replace it)")
    if fmt == "tum":
        name = _only_tool(samples, tool, "the input")
        rows = [(s.t_ns * 1e-9, s.pose(name).tracker_from_tool) for s in samples if s.pose(name).ok]
        if not rows:
            raise DataError(f"tool {name!r}: no OK pose to write to {path}")
        skipped = len(samples) - len(rows)
        if skipped:
            logger.info("%s: %d samples without an OK %r pose left out (TUM has no status)", path, skipped, name)
        write_tum(path, np.array([r[0] for r in rows]), np.stack([r[1] for r in rows]))
        return len(rows), (name,)
    samples = _select(samples, tool, "the input")
    if fmt == "mcap":
        from endoar.io.mcap import McapRecorder

        with McapRecorder(path, overwrite=True) as rec:
            for s in samples:
                rec.write_tracking(s)
            for f in video or ():
                rec.write_video(f)
    else:
        if video:
            raise DataError(f"video: only MCAP output carries video frames, not {fmt}")
        write_plus(path, samples, reference=reference or "Tracker")
    return len(samples), tuple(_tool_names(samples))


def convert(in_path, out_path, tool: str | None = None, reference: str | None = None, *,
            overwrite: bool = False) -> ConversionResult:
    """Convert a tracking recording between MCAP, .igs.mha / .igs.nrrd and TUM (formats by suffix).

    Args:
        in_path: input file.
        out_path: output file.
        tool: the one tool for TUM output (default: the only one); otherwise keep only this tool.
        reference: PLUS input: keep `<X>To<reference>` transforms as tools `X`; PLUS output: the frame plain
            tool names are expressed in (default "Tracker").
        overwrite: replace an existing output file.

    Returns:
        ConversionResult.

    Raises:
        DataError: unknown suffix, same format in and out, unreadable input, existing output, TUM ambiguity,
            a non-rigid (INVALID) pose in the input (`refuse_invalid`).
    """
    fin, fout = tracking_format(in_path), tracking_format(out_path)
    if fin == fout:
        raise DataError(f"convert: {in_path} and {out_path} are both {fin}; nothing to convert")
    if Path(out_path).exists() and not overwrite:
        raise DataError(f"{out_path}: already exists (pass overwrite=True to replace it)")
    video = None
    if fin in ("mha", "nrrd"):
        seq = read_plus(in_path, reference)
        samples = list(seq.samples)
        if fout == "mcap":
            video = seq.video_frames()
    else:
        samples = read_tracking_any(in_path, tool=tool if fin == "tum" else None)
    refuse_invalid(samples, str(in_path), tool if fin != "tum" else None)
    out_reference = reference if fout in ("mha", "nrrd") else None
    n_written, tools = write_tracking_any(out_path, samples, tool=tool, reference=out_reference,
                                          overwrite=True, video=video)
    result = ConversionResult(str(in_path), str(out_path), fin, fout, len(samples), n_written, tools)
    logger.info("converted %s (%s) -> %s (%s): %d samples, tools %s", in_path, fin, out_path, fout,
                n_written, list(tools))
    return result
