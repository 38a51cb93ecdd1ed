"""PLUS toolkit sequence files: `.igs.mha` / `.seq.mha` (MetaImage) and `.igs.nrrd` / `.seq.nrrd` (NRRD).

PLUS (plustoolkit.github.io) and 3D Slicer's Sequences module store a tracked sequence as one image
file whose text header carries per-frame custom fields:

    Seq_Frame0000_FrameNumber = 0
    Seq_Frame0000_StylusToReferenceTransform = r00 r01 r02 t0  r10 ... 0 0 0 1     (16 numbers, row-major, mm)
    Seq_Frame0000_StylusToReferenceTransformStatus = OK | INVALID (older files: MISSING, OUT_OF_VIEW, ...)
    Seq_Frame0000_Timestamp = 12.345678                                          (s)

(NRRD writes the same fields as `Seq_Frame0000_...:=value` key/value lines.) Pixel data, if any, follows
the header (`ElementDataFile = LOCAL` in MetaImage, a blank line in NRRD); tracking-only files have
`DimSize = 0 0 N` and no pixels.

Frames: PLUS names a transform "AToB", meaning the matrix maps coordinates in frame A to frame B,
i.e. endoar's `b_from_a`: `StylusToReferenceTransform` is `reference_from_stylus`. Read samples name their
tools as in the file, without the `Transform` suffix (`StylusToReference`, whose `tracker_from_tool` is
reference_from_stylus), or, with `reference="Reference"`, keep only the `<X>ToReference` transforms and name
the tools `X`.

Status mapping (PLUS -> endoar): OK -> OK; OUT_OF_VOLUME / OUT_OF_VIEW -> OUT_OF_VOLUME (matrix kept);
DISTORTED -> DISTORTED (matrix kept); anything else (INVALID, MISSING, UNKNOWN, ...) -> MISSING with an
all-NaN matrix; a non-finite matrix -> MISSING. Writing: OK -> OK, MISSING -> INVALID (identity matrix, as
PLUS and Slicer write), OUT_OF_VOLUME / DISTORTED written as such (PLUS and Slicer read non-OK as invalid).
endoar extras, ignored by PLUS/Slicer: `<T>Quality` (tool quality) and `DeviceTimestamp`.

Times: `Timestamp` (s) <-> `t_ns` exactly (decimal, 9 digits). For files written by PLUS, t_ns is PLUS's own
clock, not this host's monotonic clock.

Bad files raise `DataError` naming the path and what is wrong (wrong first line, truncated header or pixel
data, frame without Timestamp, matrix without 16 numbers, unsupported encoding); NaN matrices give
MISSING samples, never an exception.
"""

from __future__ import annotations

import gzip
import itertools
import logging
import math
import mmap
import os
import re
import zlib
from dataclasses import dataclass, field
from decimal import ROUND_HALF_EVEN, Decimal, InvalidOperation
from pathlib import Path
from types import MappingProxyType
from typing import Mapping, Sequence

import numpy as np

from endoar.errors import DataError, ShapeError
from endoar.streams.records import ToolPose, ToolStatus, TrackingSample, VideoFrame

logger = logging.getLogger(__name__)

__all__ = [
    "PlusSequence",
    "read_plus",
    "read_plus_tracking",
    "write_plus",
    "split_transform_name",
    "plus_format",
]

_FRAME_RE = re.compile(r"^Seq_Frame(\d+)_(.+)$")
_MET_TYPES = {
    "MET_UCHAR": "u1", "MET_CHAR": "i1", "MET_USHORT": "u2", "MET_SHORT": "i2", "MET_UINT": "u4", "MET_INT": "i4",
    "MET_ULONG_LONG": "u8", "MET_LONG_LONG": "i8", "MET_FLOAT": "f4", "MET_DOUBLE": "f8",
}
_NRRD_TYPES = {
    "u1": ["uchar", "unsigned char", "uint8", "uint8_t"],
    "i1": ["signed char", "int8", "int8_t", "char"],
    "u2": ["ushort", "unsigned short", "unsigned short int", "uint16", "uint16_t"],
    "i2": ["short", "short int", "signed short", "signed short int", "int16", "int16_t"],
    "u4": ["uint", "unsigned int", "uint32", "uint32_t"],
    "i4": ["int", "signed int", "int32", "int32_t"],
    "u8": ["ulonglong", "unsigned long long", "unsigned long long int", "uint64", "uint64_t"],
    "i8": ["longlong", "long long", "long long int", "signed long long", "signed long long int", "int64", "int64_t"],
    "f4": ["float"],
    "f8": ["double"],
}
_NRRD_TYPE_OF = {name: code for code, names in _NRRD_TYPES.items() for name in names}
_STATUS_FROM_PLUS = {"OK": ToolStatus.OK, "OUT_OF_VOLUME": ToolStatus.OUT_OF_VOLUME,
                     "OUT_OF_VIEW": ToolStatus.OUT_OF_VOLUME, "DISTORTED": ToolStatus.DISTORTED}
_STATUS_TO_PLUS = {ToolStatus.OK: "OK", ToolStatus.MISSING: "INVALID", ToolStatus.OUT_OF_VOLUME: "OUT_OF_VOLUME",
                   ToolStatus.DISTORTED: "DISTORTED", ToolStatus.INVALID: "INVALID"}
_IDENTITY_TEXT = "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1"
_NO_PIXEL_TYPES = {"MET_OTHER", "MET_NONE"}  # PLUS tracker-only files: element size 0, no pixel data

# Input limits (docs/security.md, "Files"): checked before anything is allocated; over a limit is a DataError.
MAX_HEADER_BYTES = 256 << 20  # the text header (~600 bytes a frame: 400,000 frames)
MAX_LINE_BYTES = 1 << 20  # one header line
MAX_PIXEL_BYTES = 1 << 30  # decoded pixel data of a whole file, absolute (read_plus(max_pixel_bytes=) to change)
COMPRESSED_FREE_BYTES = 64 << 20  # compressed pixel data may always expand to this much ...
MAX_COMPRESSION_RATIO = 250  # ... and beyond it to at most this many times its compressed size
_BAD_NAME = re.compile(r"[\s=:#]")


def plus_format(path) -> str:
    """'mha' for .mha/.mhd (MetaImage), 'nrrd' for .nrrd/.nhdr; DataError otherwise."""
    name = Path(path).name.lower()
    if name.endswith((".mha", ".mhd")):
        return "mha"
    if name.endswith((".nrrd", ".nhdr")):
        return "nrrd"
    raise DataError(f"{path}: not a PLUS sequence file (expected .igs.mha / .mha / .mhd / .igs.nrrd / .nrrd)")


def split_transform_name(name: str) -> tuple[str, str]:
    """`"StylusToReference[Transform]"` -> `("Stylus", "Reference")`: PLUS's From/To frames (the matrix is to_from_from).

    The split is at the one "To" that is followed by an upper-case letter or digit and preceded by something.

    Raises:
        DataError: no such "To", or more than one (ambiguous).
    """
    base = name[: -len("Transform")] if name.endswith("Transform") and len(name) > len("Transform") else name
    cuts = [m.start() for m in re.finditer(r"To(?=[A-Z0-9])", base) if m.start() > 0]
    if len(cuts) != 1:
        what = "no" if not cuts else "more than one"
        raise DataError(f"transform name {name!r}: {what} 'To<Frame>' separator, expected '<From>To<To>' like 'StylusToReference'")
    return base[: cuts[0]], base[cuts[0] + 2:]


@dataclass(frozen=True, eq=False)
class PlusSequence:
    """A PLUS sequence file's content.

    Attributes:
        samples: one TrackingSample per frame; tools named as in the file ("StylusToReference"), or "Stylus"
            when read with `reference=`; `tracker_from_tool` is then reference_from_stylus, mm.
        images: (N, h, w) or (N, h, w, c) pixel data in MF orientation (row 0 = top), dtype as in the file;
            None when the file holds no pixel data.
        image_ok: (N,) bool, the frames' ImageStatus (True when the field is absent); None without images.
        fields: the global header fields, in file order.
        frame_fields: per frame, the custom fields other than transforms, statuses and timestamps.
    """

    samples: tuple
    images: np.ndarray | None = None
    image_ok: np.ndarray | None = None
    fields: Mapping[str, str] = field(default_factory=dict)
    frame_fields: tuple = ()

    @property
    def tools(self) -> tuple[str, ...]:
        names: dict[str, None] = {}
        for s in self.samples:
            names.update(dict.fromkeys(s.tools))
        return tuple(names)

    def video_frames(self) -> list[VideoFrame]:
        """The frames with a valid image as VideoFrames (t_ns/frame_number of their tracking sample)."""
        if self.images is None:
            return []
        return [VideoFrame(s.t_ns, s.frame_number, img, s.device_time_s)
                for s, img, ok in zip(self.samples, self.images, self.image_ok) if ok]

    def to_dict(self) -> dict:
        return {
            "n_frames": len(self.samples),
            "tools": list(self.tools),
            "image_shape": None if self.images is None else list(self.images.shape),
            "fields": dict(self.fields),
        }


# ----------------------------------------------------------------------------------------------------------------
# Reading
# ----------------------------------------------------------------------------------------------------------------


def _parse_header(raw: bytes, path: Path, fmt: str) -> tuple[dict, dict, int | None]:
    """Return (global fields, {frame: {field: value}}, offset of local pixel data or None)."""
    fields: dict[str, str] = {}
    frames: dict[int, dict[str, str]] = {}
    pos, line_no, data_offset = 0, 0, None
    n = len(raw)
    skipped = 0

    def skip(msg, *args) -> None:
        nonlocal skipped
        skipped += 1
        if skipped <= 5:  # binary data read as a header would log every "line"
            logger.warning(msg, *args)

    while pos < n:
        if pos > MAX_HEADER_BYTES:
            raise DataError(f"{path}: header longer than {MAX_HEADER_BYTES} bytes (limit); refused")
        end = raw.find(b"\n", pos, pos + MAX_LINE_BYTES + 2)
        complete = end >= 0
        if not complete:
            if n - pos > MAX_LINE_BYTES + 1:
                raise DataError(f"{path}: header line {line_no + 1} is longer than {MAX_LINE_BYTES} bytes (limit); refused")
            end = n
        line = raw[pos:end].decode("utf-8", errors="replace").rstrip("\r")
        pos = end + 1
        line_no += 1
        if line_no == 1:
            if fmt == "mha":
                name, _, value = line.partition("=")
                if name.strip() != "ObjectType" or value.strip() != "Image":
                    raise DataError(f"{path}: wrong header: a MetaImage sequence starts with 'ObjectType = Image', got {line[:60]!r}")
            elif not line.startswith("NRRD000"):
                raise DataError(f"{path}: wrong header: a NRRD sequence starts with 'NRRD000x', got {line[:60]!r}")
            if fmt == "nrrd":
                continue
        if not complete and not (fmt == "mha" and line.split("=")[0].strip() == "ElementDataFile"):
            # (3D Slicer writes its last line, ElementDataFile, without a newline)
            raise DataError(f"{path}: truncated header (line {line_no} has no end: {line[:60]!r})")
        if fmt == "nrrd":
            if line == "":
                data_offset = pos
                break
            if line.startswith("#"):
                continue
            sep = line.find(":")
            if sep <= 0:
                skip("%s: line %d has no ':' (%r), skipped", path, line_no, line[:60])
                continue
            name = line[:sep].strip()
            value = line[sep + 2:] if line[sep + 1: sep + 2] == "=" else line[sep + 1:]
            value = value.strip()
        else:
            name, eq, value = line.partition("=")
            if not eq:
                skip("%s: line %d has no '=' (%r), skipped", path, line_no, line[:60])
                continue
            name, value = name.strip(), value.strip()
        m = _FRAME_RE.match(name)
        if m:
            frames.setdefault(int(m.group(1)), {})[m.group(2)] = value
        elif name.startswith("Seq_Frame"):
            skip("%s: line %d: frame field without a frame number (%r), skipped", path, line_no, name)
        else:
            fields[name] = value
            if fmt == "mha" and name == "ElementDataFile":
                data_offset = pos if value == "LOCAL" else None
                break
    if line_no == 0:
        raise DataError(f"{path}: empty file")
    if skipped > 5:
        logger.warning("%s: %d header lines skipped in all", path, skipped)
    return fields, frames, data_offset


def _ints(text: str | None, what: str, path: Path) -> list[int]:
    if text is None:
        raise DataError(f"{path}: missing header field {what}")
    try:
        vals = [int(v) for v in text.split()]
    except ValueError:
        raise DataError(f"{path}: {what} must be integers, got {text!r}") from None
    if not vals or any(v < 0 for v in vals):
        raise DataError(f"{path}: {what} must be non-negative integers, got {text!r}")
    return vals


def _float_token(tok: str) -> float:
    try:
        return float(tok)
    except ValueError:
        low = tok.lower()
        if "nan" in low or "#ind" in low or "#q" in low:  # C runtimes: -nan(ind), 1.#QNAN, 1.#IND
            return float("nan")
        if "inf" in low:
            return float("-inf") if low.startswith("-") else float("inf")
        raise


def _parse_matrix(text: str, where: str) -> np.ndarray:
    toks = text.split()
    if len(toks) != 16:
        raise DataError(f"{where}: expected 16 numbers (4x4 row-major), got {len(toks)}")
    try:
        return np.array([_float_token(t) for t in toks], dtype=np.float64).reshape(4, 4)
    except ValueError:
        raise DataError(f"{where}: not a number in {text[:80]!r}") from None


def _parse_time_ns(text: str, where: str) -> int:
    try:
        d = Decimal(text.strip())
        if not d.is_finite():
            raise InvalidOperation
    except InvalidOperation:
        raise DataError(f"{where}: Timestamp must be a finite number of seconds, got {text!r}") from None
    return int((d * 1_000_000_000).to_integral_value(rounding=ROUND_HALF_EVEN))


def _layout(fields: dict, fmt: str, path: Path) -> dict:
    """Image geometry from DimSize/Kinds (mha) or sizes/kinds (nrrd)."""
    size_key, kinds_key = ("DimSize", "Kinds") if fmt == "mha" else ("sizes", "kinds")
    sizes = _ints(fields.get(size_key), size_key, path)
    if kinds_key in fields:
        kinds = fields[kinds_key].split()
        if len(kinds) != len(sizes):
            raise DataError(f"{path}: {kinds_key} has {len(kinds)} entries but {size_key} has {len(sizes)}")
    else:
        kinds = ["domain"] * (len(sizes) - 1) + ["list"]
    spatial, n_frames, channels = [], None, None
    for k, s in zip(kinds, sizes):
        k = k.lower()
        if k in ("domain", "space"):
            spatial.append(s)
        elif k in ("list", "time"):
            n_frames = s
        elif k in ("vector", "rgb-color", "rgba-color", "3-color", "4-color"):
            channels = s
        else:
            raise DataError(f"{path}: unsupported {kinds_key} entry {k!r}")
    if n_frames is None:
        n_frames = 1
    if len(spatial) > 3:
        raise DataError(f"{path}: more than 3 spatial dimensions in {size_key} {sizes}")
    if channels is None:
        channels = _ints(fields.get("ElementNumberOfChannels", "1"), "ElementNumberOfChannels", path)[0] if fmt == "mha" else 1
    while len(spatial) < 2:
        spatial.append(0)
    no_pixels = math.prod(spatial) == 0 or n_frames == 0
    if fmt == "mha":
        etype = fields.get("ElementType", "MET_UCHAR").strip().upper()
        if etype in _NO_PIXEL_TYPES or (no_pixels and etype not in _MET_TYPES):
            # PLUS tracker-only recordings: ElementType = MET_OTHER, DimSize = 0 0 N, no pixel data
            return {"spatial": spatial, "n_frames": n_frames, "channels": max(1, channels), "dtype": None}
        if etype not in _MET_TYPES:
            raise DataError(f"{path}: unsupported ElementType {etype!r} (expected one of {sorted(_MET_TYPES)}, "
                            f"or MET_OTHER for tracking without images)")
        order = ">" if fields.get("BinaryDataByteOrderMSB", fields.get("ElementByteOrderMSB", "False")).lower() == "true" else "<"
        code = _MET_TYPES[etype]
    else:
        tname = fields.get("type", "unsigned char").lower()
        if tname not in _NRRD_TYPE_OF:
            if no_pixels:
                return {"spatial": spatial, "n_frames": n_frames, "channels": max(1, channels), "dtype": None}
            raise DataError(f"{path}: unsupported NRRD type {tname!r}")
        order = ">" if fields.get("endian", "little").lower() == "big" else "<"
        code = _NRRD_TYPE_OF[tname]
    dtype = np.dtype(order + code) if code[1] != "1" else np.dtype(code)
    return {"spatial": spatial, "n_frames": n_frames, "channels": max(1, channels), "dtype": dtype}


def _data_file(path: Path, source: str) -> Path:
    """The detached pixel-data file a header names, resolved only inside the header's own folder.

    Raises:
        DataError: an absolute path, a path leaving the folder (`..`, a symlink pointing out), a file list or
            pattern (`LIST`, `%d`), or a file that is not there.
    """
    if source.upper().startswith("LIST") or "%" in source:
        raise DataError(f"{path}: pixel data file lists/patterns ({source[:60]!r}) are not supported")
    if os.path.isabs(source) or source.startswith(("/", "\\")) or re.match(r"^[A-Za-z]:", source):
        raise DataError(f"{path}: pixel data file {source[:60]!r} is an absolute path; only a file next to the "
                        f"header (in its folder) is read")
    folder = path.parent.resolve()
    target = (folder / source).resolve()
    if folder not in target.parents:
        raise DataError(f"{path}: pixel data file {source[:60]!r} is outside the header's folder; refused")
    if not target.is_file():
        raise DataError(f"{path}: pixel data file {source[:60]!r} not found next to it")
    return target


def _inflate(view, wbits: int, expected: int, path: Path) -> bytes:
    """Decompress zlib/gzip `view`, producing at most `expected` bytes (more is never allocated)."""
    out, rest = [], view
    got = 0
    while got < expected and len(rest):
        d = zlib.decompressobj(wbits)
        piece = d.decompress(rest, expected - got)
        out.append(piece)
        got += len(piece)
        if not d.eof:
            break  # output limit reached, or the stream is cut short
        rest = d.unused_data  # gzip: a next member
    return out[0] if len(out) == 1 else b"".join(out)


def _pixel_bytes(raw, fields: dict, fmt: str, path: Path, data_offset: int | None, expected: int) -> bytes:
    if fmt == "mha":
        source = fields.get("ElementDataFile")
        if source is None:
            raise DataError(f"{path}: header declares pixel data but has no ElementDataFile line (truncated?)")
        compressed = fields.get("CompressedData", "False").lower() == "true"
        encoding = "zlib" if compressed else "raw"
    else:
        source = fields.get("data file", fields.get("datafile"))
        encoding = fields.get("encoding", "raw").lower()
        if encoding in ("gz", "gzip"):
            encoding = "gzip"
        elif encoding != "raw":
            raise DataError(f"{path}: NRRD encoding {encoding!r} not supported (raw or gzip)")
    if source in (None, "LOCAL"):
        if data_offset is None:
            raise DataError(f"{path}: no end of header found before the pixel data (truncated?)")
        return _decode_pixels(raw, data_offset, fields, encoding, path, expected)
    other = _data_file(path, source)
    with open(other, "rb") as f:
        if os.fstat(f.fileno()).st_size == 0:
            return _decode_pixels(b"", 0, fields, encoding, path, expected)
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data:
            return _decode_pixels(data, 0, fields, encoding, path, expected)


def _decode_pixels(raw, start: int, fields: dict, encoding: str, path: Path, expected: int) -> bytes:
    stop = len(raw)
    if encoding == "raw":
        if stop - start < expected:
            raise DataError(f"{path}: truncated pixel data: expected {expected} bytes, got {stop - start}")
        return bytes(raw[start: start + expected])
    size = fields.get("CompressedDataSize")
    if encoding == "zlib" and size is not None and size.strip().isdigit() and int(size) > 0:
        stop = min(stop, start + int(size))
    n_in = stop - start
    allowed = max(COMPRESSED_FREE_BYTES, MAX_COMPRESSION_RATIO * n_in)
    if expected > allowed:
        raise DataError(f"{path}: {n_in} bytes of compressed pixel data would expand to {expected} bytes "
                        f"(limit: max({COMPRESSED_FREE_BYTES}, {MAX_COMPRESSION_RATIO} x the compressed size)); refused")
    view = memoryview(raw)
    try:
        blob = _inflate(view[start:stop], zlib.MAX_WBITS if encoding == "zlib" else 16 + zlib.MAX_WBITS, expected, path)
    except zlib.error as exc:
        raise DataError(f"{path}: compressed pixel data is corrupt or truncated ({exc})") from None
    finally:
        view.release()
    if len(blob) < expected:
        raise DataError(f"{path}: compressed pixel data is corrupt or truncated: expected {expected} bytes, "
                        f"it decodes to {len(blob)}")
    return blob


def _orient(images: np.ndarray, orientation: str, path: Path, is_2d: bool) -> np.ndarray:
    """Flip 2D frames (N, h, w[, c]) from the file's UltrasoundImageOrientation to MF (row 0 = top, column 0 = left)."""
    o = orientation.upper()
    if o in ("MF", "", "??", "XX") or len(o) != 2 or not is_2d:
        if o not in ("MF", "", "??", "XX"):
            logger.info("%s: UltrasoundImageOrientation %r kept as stored", path, orientation)
        return images
    if o == "UF":
        return images[:, :, ::-1].copy()
    if o == "MN":
        return images[:, ::-1].copy()
    if o == "UN":
        return images[:, ::-1, ::-1].copy()
    logger.info("%s: UltrasoundImageOrientation %r kept as stored", path, orientation)
    return images


def read_plus(path, reference: str | None = None, *, max_pixel_bytes: int = MAX_PIXEL_BYTES) -> PlusSequence:
    """Read a PLUS sequence file (.igs.mha / .seq.mha / .mhd / .igs.nrrd / .nrrd).

    Args:
        path: the file.
        reference: keep only transforms `<X>To<reference>` and name their tools `X` (default: all transforms,
            tools named `<X>To<Y>`).
        max_pixel_bytes: refuse files whose decoded pixel data would be larger (default `MAX_PIXEL_BYTES`, 1 GiB).

    Tracker-only recordings (`ElementType = MET_OTHER`, `DimSize = 0 0 N`, no pixel data, `ImageStatus =
    INVALID`) give the tracking samples and `images = None`. A detached pixel-data file is read only from the
    header's own folder. Poses that are not rigid (scaled, sheared, bad last row) are flagged INVALID by
    `ToolPose` (`endoar.geometry.transforms.rigid_error` > `RIGID_TOLERANCE`).

    Returns:
        PlusSequence.

    Raises:
        DataError: missing file, wrong first line, truncated header or pixels, inconsistent DimSize/frames,
            frame without Timestamp, malformed matrix, no transform to `reference`, a pixel-data file outside the
            header's folder, sizes over the input limits (docs/security.md, "Files").
    """
    path = Path(path)
    fmt = plus_format(path)
    if not path.is_file():
        raise DataError(f"{path}: file not found")
    with open(path, "rb") as f:
        if os.fstat(f.fileno()).st_size == 0:
            raise DataError(f"{path}: empty file")
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as raw:  # pages in only what is read
            return _read_plus(raw, path, fmt, reference, max_pixel_bytes)


def _read_plus(raw, path: Path, fmt: str, reference: str | None, max_pixel_bytes: int) -> PlusSequence:
    fields, frames, data_offset = _parse_header(raw, path, fmt)
    lay = _layout(fields, fmt, path)
    n = lay["n_frames"]
    if not frames and n > 0:
        raise DataError(f"{path}: no Seq_Frame fields (not a sequence file, or truncated header)")
    if frames and max(frames) >= n:
        raise DataError(f"{path}: frame {max(frames)} is beyond the {n} frames declared in the header")
    if len(frames) < n:
        missing = list(itertools.islice((k for k in range(n) if k not in frames), 5))
        raise DataError(f"{path}: truncated or missing fields: the header declares {n} frames, "
                        f"{n - len(frames)} have no fields (first: {missing})")

    # transforms, in order of first appearance
    names: dict[str, None] = {}
    for k in range(n):
        for key in frames[k]:
            if key.endswith("Transform"):
                names.setdefault(key, None)
    tool_of: dict[str, str] = {}
    for key in names:
        base = key[: -len("Transform")]
        if reference is None:
            tool_of[key] = base
        else:
            try:
                src, dst = split_transform_name(base)
            except DataError:
                continue
            if dst == reference:
                tool_of[key] = src
    if reference is not None and not tool_of:
        raise DataError(f"{path}: no transform to reference {reference!r}; transforms: {[k[:-9] for k in names]}")

    samples, extras = [], []
    for k in range(n):
        ff = frames[k]
        where = f"{path}: frame {k}"
        if "Timestamp" not in ff:
            raise DataError(f"{where}: missing field Timestamp")
        t_ns = _parse_time_ns(ff["Timestamp"], where)
        try:
            frame_number = int(ff.get("FrameNumber", k))
        except ValueError:
            raise DataError(f"{where}: FrameNumber must be an integer, got {ff['FrameNumber']!r}") from None
        device_time_s = None
        if "DeviceTimestamp" in ff:
            try:
                device_time_s = float(ff["DeviceTimestamp"])
            except ValueError:
                raise DataError(f"{where}: DeviceTimestamp must be a number, got {ff['DeviceTimestamp']!r}") from None
        tools = {}
        for key, tool in tool_of.items():
            if key not in ff:
                tools[tool] = ToolPose.missing()
                continue
            m = _parse_matrix(ff[key], f"{where} {key}")
            status_text = ff.get(key + "Status", "OK").strip().upper()
            status = _STATUS_FROM_PLUS.get(status_text, ToolStatus.MISSING)
            if status is ToolStatus.MISSING or not np.all(np.isfinite(m)):
                if status is ToolStatus.OK:
                    logger.info("%s %s: non-finite matrix flagged MISSING", where, key)
                pose = ToolPose.missing()
            else:
                q = ff.get(key[: -len("Transform")] + "Quality")
                try:
                    quality = float("nan") if q is None else float(q)
                except ValueError:
                    quality = float("nan")
                pose = ToolPose(m, status, quality)
            tools[tool] = pose
        samples.append(TrackingSample(t_ns, frame_number, tools, device_time_s))
        skip = set(names) | {k2 + "Status" for k2 in names} | {"Timestamp", "FrameNumber", "DeviceTimestamp"}
        extras.append(MappingProxyType({a: b for a, b in ff.items() if a not in skip
                                        and not (a.endswith("Quality") and a[:-7] + "Transform" in names)}))

    images = image_ok = None
    spatial, c, dtype = lay["spatial"], lay["channels"], lay["dtype"]
    npix = math.prod(spatial)
    has_status = any("ImageStatus" in frames[k] for k in range(n))
    if dtype is not None and npix > 0 and n > 0 and not (npix == 1 and not has_status):
        expected = n * npix * c * dtype.itemsize
        if expected > max_pixel_bytes:
            raise DataError(f"{path}: the header declares {expected} bytes of pixel data ({n} frames of "
                            f"{'x'.join(map(str, spatial))} x {c} x {dtype.itemsize} bytes), over the limit of "
                            f"{max_pixel_bytes}; refused")
        blob = _pixel_bytes(raw, fields, fmt, path, data_offset, expected)
        arr = np.frombuffer(blob, dtype=dtype)
        w, h = spatial[0], spatial[1]
        d = spatial[2] if len(spatial) == 3 else 1
        shape = ((n, h, w) if d == 1 else (n, d, h, w)) + ((c,) if c > 1 else ())
        images = arr.reshape(shape).astype(dtype.newbyteorder("=") if dtype.itemsize > 1 else dtype, copy=False)
        orientation = fields.get("UltrasoundImageOrientation", fields.get("ultrasound image orientation", "MF"))
        images = _orient(images, orientation, path, is_2d=d == 1)
        images.setflags(write=False)
        image_ok = np.array([frames[k].get("ImageStatus", "OK").strip().upper() == "OK" for k in range(n)])
    return PlusSequence(tuple(samples), images, image_ok, MappingProxyType(fields), tuple(extras))


def read_plus_tracking(path, reference: str | None = None) -> list[TrackingSample]:
    """The TrackingSamples of a PLUS sequence file (see `read_plus`)."""
    return list(read_plus(path, reference).samples)


# ----------------------------------------------------------------------------------------------------------------
# Writing
# ----------------------------------------------------------------------------------------------------------------


def _fmt_time(t_ns: int) -> str:
    sign = "-" if t_ns < 0 else ""
    a = abs(int(t_ns))
    return f"{sign}{a // 1_000_000_000}.{a % 1_000_000_000:09d}"


def _fmt_number(v: float) -> str:
    s = repr(float(v))  # shortest text that reads back to the same double
    return s[:-2] if s.endswith(".0") else s


def _fmt_matrix(m: np.ndarray) -> str:
    return " ".join(_fmt_number(v) for v in m.ravel())


def _field_name(tool: str, reference: str) -> str:
    try:
        split_transform_name(tool)
        base = tool
    except DataError:
        base = f"{tool}To{reference}"
    if _BAD_NAME.search(base):
        raise DataError(f"tool name {tool!r}: PLUS field names cannot hold spaces, '=', ':' or '#'")
    return base


def write_plus(path, samples: Sequence[TrackingSample], *, images=None, reference: str = "Tracker",
               compress: bool = False, image_type: str | None = None) -> Path:
    """Write TrackingSamples (and optional images) as a PLUS sequence file that PLUS and 3D Slicer read.

    Tool names that already read `<From>To<To>` (e.g. "StylusToReference") are written as they are; plain
    names ("Stylus") become `<tool>To<reference>` (the samples' tracker frame is `reference`). Every frame
    holds every tool; a tool absent from a sample, MISSING, or with a non-finite matrix is written as the
    identity with status INVALID. The file is written to a temporary name and renamed, so a crash never
    leaves half a file.

    Args:
        path: .mha (MetaImage, e.g. name.igs.mha) or .nrrd (e.g. name.igs.nrrd).
        samples: N TrackingSamples (N >= 1).
        images: None, an (N, h, w) / (N, h, w, c) array, or a length-N sequence of arrays or None (None =
            no image for that frame: ImageStatus INVALID, blank pixels). Row 0 = top (MF orientation).
        reference: the frame plain tool names are expressed in.
        compress: zlib (mha, CompressedData) or gzip (nrrd) pixel data.
        image_type: UltrasoundImageType; default BRIGHTNESS for 1 channel, RGB_COLOR for 3.

    Returns:
        the path written.

    Raises:
        DataError: bad suffix, no samples, bad tool names; ShapeError: images not matching the samples.
    """
    path = Path(path)
    fmt = plus_format(path)
    if path.name.lower().endswith((".mhd", ".nhdr")):
        raise DataError(f"{path}: writing detached headers (.mhd/.nhdr) is not supported; use .mha or .nrrd")
    samples = list(samples)
    if not samples:
        raise DataError("samples: expected at least one TrackingSample, got none")
    for i, s in enumerate(samples):
        if not isinstance(s, TrackingSample):
            raise DataError(f"samples[{i}]: expected a TrackingSample, got {type(s).__name__}")
    if _BAD_NAME.search(reference) or not reference:
        raise DataError(f"reference: expected a frame name without spaces, '=', ':' or '#', got {reference!r}")
    n = len(samples)
    tools: dict[str, str] = {}
    for s in samples:
        for name in s.tools:
            if name not in tools:
                tools[name] = _field_name(str(name), reference)
    if len(set(tools.values())) != len(tools):
        raise DataError(f"samples: tool names {list(tools)} map to duplicate PLUS transform names")

    # images -> (N, h, w[, c]) uint8 block + validity
    pixels, img_ok, shape = None, None, None
    if images is not None:
        frames_list = list(images) if not isinstance(images, np.ndarray) else list(images)
        if len(frames_list) != n:
            raise ShapeError(f"images: expected {n} frames (one per sample), got {len(frames_list)}")
        ref = next((np.asarray(f) for f in frames_list if f is not None), None)
        if ref is None:
            raise ShapeError("images: every frame is None")
        if ref.dtype != np.uint8 or ref.ndim not in (2, 3) or (ref.ndim == 3 and ref.shape[2] not in (1, 3, 4)):
            raise ShapeError(f"images: expected uint8 (h, w) or (h, w, c) frames, got {ref.dtype} {ref.shape}")
        shape = ref.shape
        block = np.zeros((n,) + shape, dtype=np.uint8)
        img_ok = np.zeros(n, dtype=bool)
        for i, f in enumerate(frames_list):
            if f is None:
                continue
            f = np.asarray(f)
            if f.shape != shape or f.dtype != np.uint8:
                raise ShapeError(f"images[{i}]: expected {shape} uint8 like frame 0, got {f.dtype} {f.shape}")
            block[i] = f
            img_ok[i] = True
        pixels = block.tobytes()
    h, w = (shape[0], shape[1]) if shape else (0, 0)
    c = (shape[2] if len(shape) == 3 else 1) if shape else 1
    itype = image_type or ("BRIGHTNESS" if c == 1 else "RGB_COLOR")
    if compress and pixels is not None:
        pixels = zlib.compress(pixels) if fmt == "mha" else gzip.compress(pixels, mtime=0)

    frame_lines: list[tuple[str, str]] = []
    for i, s in enumerate(samples):
        pre = f"Seq_Frame{i:04d}_"
        frame_lines.append((pre + "FrameNumber", str(int(s.frame_number))))
        if pixels is not None:
            frame_lines.append((pre + "ImageStatus", "OK" if img_ok[i] else "INVALID"))
        for name, base in tools.items():
            pose = s.tools.get(name)
            if pose is None or pose.status is ToolStatus.MISSING or not np.all(np.isfinite(pose.tracker_from_tool)):
                frame_lines.append((pre + base + "Transform", _IDENTITY_TEXT))
                frame_lines.append((pre + base + "TransformStatus", "INVALID"))
                continue
            frame_lines.append((pre + base + "Transform", _fmt_matrix(pose.tracker_from_tool)))
            frame_lines.append((pre + base + "TransformStatus", _STATUS_TO_PLUS[pose.status]))
            if math.isfinite(pose.quality):
                frame_lines.append((pre + base + "Quality", repr(float(pose.quality))))
        if s.device_time_s is not None and math.isfinite(s.device_time_s):
            frame_lines.append((pre + "DeviceTimestamp", repr(float(s.device_time_s))))
        frame_lines.append((pre + "Timestamp", _fmt_time(s.t_ns)))
        frame_lines.append((pre + "UnfilteredTimestamp", _fmt_time(s.t_ns)))

    if fmt == "mha":
        head = [
            ("ObjectType", "Image"),
            ("NDims", "3"),
            ("AnatomicalOrientation", "RAI"),
            ("BinaryData", "True"),
            ("BinaryDataByteOrderMSB", "False"),
            ("CenterOfRotation", "0 0 0"),
            ("CompressedData", "True" if compress and pixels is not None else "False"),
        ]
        if compress and pixels is not None:
            head.append(("CompressedDataSize", str(len(pixels))))
        head.append(("DimSize", f"{w} {h} {n}"))
        if pixels is not None:
            head.append(("ElementNumberOfChannels", str(c)))
        head += [
            ("ElementSpacing", "1 1 1"),
            ("ElementType", "MET_UCHAR"),
            ("Kinds", "domain domain list"),
            ("Offset", "0 0 0"),
            ("TransformMatrix", "1 0 0 0 1 0 0 0 1"),
            ("UltrasoundImageOrientation", "MF"),
        ]
        if pixels is not None:
            head.append(("UltrasoundImageType", itype))
        text = "".join(f"{k} = {v}\n" for k, v in head)
        text += "".join(f"{k} = {v}\n" for k, v in frame_lines)
        text += "ElementDataFile = LOCAL\n"
    else:
        vec = c > 1
        lines = [
            "NRRD0004",
            "# Complete NRRD file format specification at:",
            "# http://teem.sourceforge.net/nrrd/format.html",
            "# PLUS sequence file written by endoar",
            "type: unsigned char",
            f"dimension: {4 if vec else 3}",
            "space dimension: 2",
            f"sizes: {f'{c} ' if vec else ''}{w} {h} {n}",
            f"kinds: {'vector ' if vec else ''}domain domain list",
            "endian: little",
            f"encoding: {'gzip' if compress and pixels is not None else 'raw'}",
            f"space directions: {'none ' if vec else ''}(1,0) (0,1) none",
            "space origin: (0,0)",
            "UltrasoundImageOrientation:=MF",
        ]
        if pixels is not None:
            lines.append(f"UltrasoundImageType:={itype}")
        text = "".join(f"{ln}\n" for ln in lines)
        text += "".join(f"{k}:={v}\n" for k, v in frame_lines)
        text += "\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".part")
    with open(tmp, "wb") as f:
        f.write(text.encode("utf-8"))
        if pixels is not None:
            f.write(pixels)
    os.replace(tmp, path)
    logger.debug("%s: wrote %d frames, tools %s", path, n, list(tools.values()))
    return path
