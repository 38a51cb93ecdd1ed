"""Crash-safe MCAP recording of the pipeline's streams, and replay of a recording as a Source.

Format (topics, schemas, units) is documented in docs/recording_format.md. In short: every message is JSON
with a JSON-Schema (`jsonschema` encoding), so Foxglove Studio opens the file directly:

- `/tracking`     `endoar.TrackingSample`    per tool `tracker_from_tool` 4x4 row-major in mm, status, quality;
- `/tf`           `foxglove.FrameTransforms` the OK tools as frames `tracker -> <tool>` (metres, Foxglove's unit);
- `/video`        `foxglove.CompressedImage` PNG (lossless) or JPEG, base64 in `data`;
- `/depth`        `foxglove.RawImage` 32FC1 (float32 mm, NaN invalid) or `foxglove.CompressedImage` 16-bit PNG in um;
- `/annotations`  `endoar.Annotation`, `/events` `foxglove.Log`, `/ground_truth` `endoar.TrackingSample`;
- `/fbg`          `endoar.FBGSample`         Bragg wavelengths and shifts of one fibre's gratings, pm (null = peak lost).

Crash safety: the MCAP summary is only written at `close()`. The recorder therefore writes small chunks and
finishes + flushes the current chunk to the OS every `flush_interval_s` (0.5 s) or `flush_every` messages,
whichever comes first, so a SIGKILL loses at most the messages since the last flush. The reader streams
the file record by record (no summary, no footer needed) and recovers chunk by chunk: a chunk that fails
its CRC or does not decompress is skipped and counted (`corrupt_chunks`), the chunks after it are read
(their channels come from the summary of a closed file, or from the `endoar.channels` metadata record the
recorder writes outside chunks); a torn end stops the stream with everything before it (`truncated`).
Memory is bounded by one chunk plus a few bytes of index per chunk; every size a file claims is checked
against the input limits below (MAX_CHUNK_BYTES ..., docs/security.md, "Files") before anything is allocated.

Log times are the records' `t_ns` (host monotonic clock, ns); the `endoar.clock` metadata record holds
the wall-clock offset at the start of the recording.
"""

from __future__ import annotations

import base64
import enum
import json
import logging
import math
import os
import re
import struct
import zlib
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping

import cv2
import numpy as np

from endoar.streams.records import FBGSample
from endoar.errors import DataError, ShapeError
from endoar.geometry.transforms import quat_xyzw_from_transform
from endoar.streams.records import DepthFrame, ToolPose, ToolStatus, TrackingSample, VideoFrame, now_ns

logger = logging.getLogger(__name__)

__all__ = [
    "McapRecorder",
    "McapReplay",
    "RecordedMessage",
    "RecordingInfo",
    "iter_messages",
    "decode_message",
    "read_tracking",
    "read_video",
    "read_depth",
    "read_fbg",
    "TOPIC_FBG",
    "recording_info",
    "SCHEMAS",
    "TOPIC_TRACKING",
    "TOPIC_TF",
    "TOPIC_VIDEO",
    "TOPIC_DEPTH",
    "TOPIC_ANNOTATIONS",
    "TOPIC_EVENTS",
    "TOPIC_GROUND_TRUTH",
    "DEFAULT_REPLAY_TOPICS",
]

TOPIC_TRACKING = "/tracking"
TOPIC_TF = "/tf"
TOPIC_VIDEO = "/video"
TOPIC_DEPTH = "/depth"
TOPIC_ANNOTATIONS = "/annotations"
TOPIC_EVENTS = "/events"
TOPIC_GROUND_TRUTH = "/ground_truth"
TOPIC_FBG = "/fbg"
DEFAULT_REPLAY_TOPICS = (TOPIC_TRACKING, TOPIC_VIDEO, TOPIC_DEPTH)

_MCAP_MAGIC = b"\x89MCAP0\r\n"
_NS = 1_000_000_000
_LOG_LEVELS = {"DEBUG": 1, "INFO": 2, "WARNING": 3, "ERROR": 4, "FATAL": 5}

# ----------------------------------------------------------------------------------------------------------------
# Schemas: the official Foxglove JSON schemas (github.com/foxglove/schemas, jsonschema/), plus endoar's extra
# fields (t_ns, frame_number, ...) declared as extra properties. Foxglove matches on the schema name and ignores
# properties it does not know, so the files open in Foxglove Studio as images / transforms / logs.
# ----------------------------------------------------------------------------------------------------------------

_TIME = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
    },
}
_EXTRA = {
    "t_ns": {"type": "integer", "description": "endoar: host monotonic acquisition time, ns"},
    "frame_number": {"type": "integer", "description": "endoar: the device's frame counter"},
    "device_time_s": {"type": ["number", "null"], "description": "endoar: the device's own timestamp, s"},
}


def _schema(title: str, description: str, properties: dict) -> dict:
    return {"title": title, "description": description, "type": "object", "properties": properties}


_VEC3 = {"title": "foxglove.Vector3", "type": "object",
         "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"title": "foxglove.Quaternion", "type": "object",
         "properties": {k: {"type": "number"} for k in "xyzw"}}
_FRAME_TRANSFORM = _schema(
    "foxglove.FrameTransform",
    "A transform between two reference frames in 3D space",
    {
        "timestamp": {**_TIME, "description": "Timestamp of transform"},
        "parent_frame_id": {"type": "string", "description": "Name of the parent frame"},
        "child_frame_id": {"type": "string", "description": "Name of the child frame"},
        "translation": {**_VEC3, "description": "Translation component of the transform, m"},
        "rotation": {**_QUAT, "description": "Rotation component of the transform"},
    },
)
_MATRIX16 = {
    "type": ["array", "null"],
    "items": {"type": ["number", "null"]},
    "minItems": 16,
    "maxItems": 16,
    "description": "4x4 row-major, mm; null (or null entries) where not finite",
}

SCHEMAS: dict[str, dict] = {
    "foxglove.CompressedImage": _schema(
        "foxglove.CompressedImage",
        "A compressed image",
        {
            "timestamp": {**_TIME, "description": "Timestamp of image"},
            "frame_id": {"type": "string", "description": "Frame of reference for the image (camera optical frame)"},
            "data": {"type": "string", "contentEncoding": "base64", "description": "Compressed image data"},
            "format": {"type": "string", "description": "Image format: `jpeg` or `png`"},
            **_EXTRA,
            "source_t_ns": {"type": "integer", "description": "endoar depth: t_ns of the source video frame"},
            "depth_encoding": {"type": "string", "description": "endoar depth: `png16_um` = uint16 micrometres, 0 invalid"},
        },
    ),
    "foxglove.RawImage": _schema(
        "foxglove.RawImage",
        "A raw image",
        {
            "timestamp": {**_TIME, "description": "Timestamp of image"},
            "frame_id": {"type": "string", "description": "Frame of reference for the image (camera optical frame)"},
            "width": {"type": "integer", "minimum": 0, "description": "Image width"},
            "height": {"type": "integer", "minimum": 0, "description": "Image height"},
            "encoding": {"type": "string", "description": "Encoding of the raw image data (32FC1: float32 little-endian)"},
            "step": {"type": "integer", "minimum": 0, "description": "Byte length of a single row"},
            "data": {"type": "string", "contentEncoding": "base64", "description": "Raw image data"},
            **_EXTRA,
            "source_t_ns": {"type": "integer", "description": "endoar depth: t_ns of the source video frame"},
        },
    ),
    "foxglove.FrameTransforms": _schema(
        "foxglove.FrameTransforms",
        "An array of FrameTransform messages",
        {"transforms": {"type": "array", "items": _FRAME_TRANSFORM, "description": "Array of transforms"}},
    ),
    "foxglove.Log": _schema(
        "foxglove.Log",
        "A log message",
        {
            "timestamp": {**_TIME, "description": "Timestamp of log message"},
            "level": {"type": "integer", "minimum": 0, "maximum": 5,
                      "description": "Log level: 0 UNKNOWN, 1 DEBUG, 2 INFO, 3 WARNING, 4 ERROR, 5 FATAL"},
            "message": {"type": "string", "description": "Log message"},
            "name": {"type": "string", "description": "Process or node name"},
            "file": {"type": "string", "description": "Filename"},
            "line": {"type": "integer", "minimum": 0, "description": "Line number in the file"},
            "t_ns": _EXTRA["t_ns"],
            "event": {"type": "string", "description": "endoar: event name"},
            "payload": {"description": "endoar: event payload (any JSON)"},
        },
    ),
    "endoar.TrackingSample": _schema(
        "endoar.TrackingSample",
        "All tools of one tracker frame (endoar.streams.records.TrackingSample)",
        {
            "timestamp": {**_TIME, "description": "t_ns as sec/nsec"},
            **_EXTRA,
            "tools": {
                "type": "array",
                "items": {
                    "type": "object",
                    "properties": {
                        "name": {"type": "string"},
                        "status": {"type": "string", "enum": [s.value for s in ToolStatus]},
                        "quality": {"type": ["number", "null"], "description": "tracker error indicator, lower is better"},
                        "tracker_from_tool": _MATRIX16,
                    },
                    "required": ["name", "status", "tracker_from_tool"],
                },
            },
        },
    ),
    "endoar.FBGSample": _schema(
        "endoar.FBGSample",
        "One interrogator reading of all gratings of a fibre (endoar.devices.fbg.FBGSample)",
        {
            "timestamp": {**_TIME, "description": "t_ns as sec/nsec"},
            **_EXTRA,
            "wavelength_pm": {"type": "array", "items": {"type": ["number", "null"]},
                              "description": "Bragg peak wavelengths, pm; null where the peak was lost"},
            "shift_pm": {"type": "array", "items": {"type": ["number", "null"]},
                         "description": "shifts from the reference spectrum (robot at rest), pm; null where lost"},
        },
    ),
    "endoar.Annotation": _schema(
        "endoar.Annotation",
        "A free-form annotation (JSON object)",
        {"timestamp": _TIME, "t_ns": _EXTRA["t_ns"], "annotation": {"type": "object"}},
    ),
}


# ----------------------------------------------------------------------------------------------------------------
# Small helpers
# ----------------------------------------------------------------------------------------------------------------


def _mcap():
    try:
        import mcap.exceptions  # noqa: F401
        import mcap.records  # noqa: F401
        import mcap.stream_reader  # noqa: F401
        import mcap.writer  # noqa: F401
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("MCAP recording needs the 'mcap' package: pip install mcap") from exc
    return mcap


def _check_t_ns(t_ns, name: str = "t_ns") -> int:
    try:
        t = int(t_ns)
    except (TypeError, ValueError):
        raise DataError(f"{name}: expected an integer time in ns, got {t_ns!r}") from None
    if t < 0 or t >= 2**64:
        raise DataError(f"{name}: expected 0 <= t_ns < 2**64 (MCAP log time), got {t}")
    return t


def _stamp(t_ns: int) -> dict:
    return {"sec": t_ns // _NS, "nsec": t_ns % _NS}


def _num(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _matrix_list(m: np.ndarray) -> list | None:
    flat = m.ravel()
    if np.all(np.isfinite(flat)):
        return flat.tolist()
    if not np.any(np.isfinite(flat)):
        return None
    return [float(v) if math.isfinite(v) else None for v in flat.tolist()]


def _sanitize(obj):
    """JSON-ready copy: numpy -> lists/scalars, non-finite floats -> None."""
    if isinstance(obj, dict):
        return {str(k): _sanitize(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_sanitize(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _sanitize(obj.tolist())
    if isinstance(obj, np.generic):
        return _sanitize(obj.item())
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, enum.Enum):
        return _sanitize(obj.value)
    return obj


def _encode_image(image: np.ndarray, fmt: str, jpeg_quality: int, png_compression: int) -> bytes:
    img = np.asarray(image)
    if img.dtype != np.uint8:
        raise ShapeError(f"image: expected dtype uint8, got {img.dtype}")
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    elif img.ndim != 2:
        raise ShapeError(f"image: expected shape (h, w, 3) RGB or (h, w) grey, got {img.shape}")
    if fmt == "png":
        ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, int(png_compression)])
    else:
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    if not ok:  # pragma: no cover - OpenCV failure
        raise DataError(f"image: OpenCV could not encode a {img.shape} image as {fmt}")
    return buf.tobytes()


def _decode_image(data: bytes, where: str) -> np.ndarray:
    arr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if arr is None:
        raise DataError(f"{where}: image data could not be decoded")
    if arr.ndim == 3 and arr.shape[2] == 3:
        arr = cv2.cvtColor(arr, cv2.COLOR_BGR2RGB)
    elif arr.ndim == 3 and arr.shape[2] == 4:
        arr = cv2.cvtColor(arr, cv2.COLOR_BGRA2RGBA)
    return arr


def _b64decode(s, where: str) -> bytes:
    try:
        return base64.b64decode(s, validate=True)
    except (TypeError, ValueError) as exc:
        raise DataError(f"{where}: 'data' is not valid base64 ({exc})") from None


# ----------------------------------------------------------------------------------------------------------------
# Recorder
# ----------------------------------------------------------------------------------------------------------------

class McapRecorder:
    """Stream records to an MCAP file that survives the process being killed.

    Use as a context manager (or call `close()`); every `write_*` is thread-safe and returns at once
    (encoding happens in the caller's thread, the file write under a lock).

        with McapRecorder("session.mcap") as rec:
            rec.write_tracking(sample)
            rec.write_video(frame)

    Args:
        path: output file (.mcap). Its parent directories are created.
        image_format: "png" (lossless, bit-exact round trip) or "jpeg" for `write_video`.
        jpeg_quality: 1..100, JPEG only.
        png_compression: zlib level 0..9 for PNG (1 = fast, the default; 9 = smallest).
        depth_format: "raw" (foxglove.RawImage 32FC1, float32 mm, exact) or "png16_um"
            (16-bit PNG in micrometres: 1 um resolution, 0..65.535 mm; outside that range -> invalid).
        compression: MCAP chunk compression, "zstd", "lz4" or "none".
        chunk_size: bytes after which a chunk is closed even between flushes (bounds memory).
        flush_every: close the chunk and flush to the OS after this many messages ...
        flush_interval_s: ... or when this much time has passed since the last flush (checked at each write).
        fsync: also `os.fsync` at each flush (survives power loss, not only a killed process; slower).
        tf: also publish OK tools as `foxglove.FrameTransforms` on `/tf` (so Foxglove's 3D panel shows them).
        tracker_frame: parent frame id of `/tf` transforms.
        camera_frame: frame id of images.
        overwrite: replace an existing file (default: refuse, a recording is precious).
        metadata: extra key -> value strings stored in an `endoar.session` metadata record.

    Raises:
        DataError: bad option, or `path` exists and `overwrite` is False.
    """

    def __init__(
        self,
        path,
        *,
        image_format: str = "png",
        jpeg_quality: int = 90,
        png_compression: int = 1,
        depth_format: str = "raw",
        compression: str = "zstd",
        chunk_size: int = 1 << 20,
        flush_every: int = 64,
        flush_interval_s: float = 0.5,
        fsync: bool = False,
        tf: bool = True,
        tracker_frame: str = "tracker",
        camera_frame: str = "camera",
        overwrite: bool = False,
        metadata: Mapping[str, str] | None = None,
    ) -> None:
        mcap = _mcap()
        if image_format not in ("png", "jpeg"):
            raise DataError(f"image_format: expected 'png' or 'jpeg', got {image_format!r}")
        if not 1 <= int(jpeg_quality) <= 100:
            raise DataError(f"jpeg_quality: expected 1..100, got {jpeg_quality}")
        if not 0 <= int(png_compression) <= 9:
            raise DataError(f"png_compression: expected 0..9, got {png_compression}")
        if depth_format not in ("raw", "png16_um"):
            raise DataError(f"depth_format: expected 'raw' or 'png16_um', got {depth_format!r}")
        comp = {"zstd": mcap.writer.CompressionType.ZSTD, "lz4": mcap.writer.CompressionType.LZ4,
                "none": mcap.writer.CompressionType.NONE}
        if compression not in comp:
            raise DataError(f"compression: expected one of {sorted(comp)}, got {compression!r}")
        if int(chunk_size) < 1024:
            raise DataError(f"chunk_size: expected >= 1024 bytes, got {chunk_size}")
        if int(flush_every) < 1:
            raise DataError(f"flush_every: expected >= 1 message, got {flush_every}")
        if not float(flush_interval_s) > 0:
            raise DataError(f"flush_interval_s: expected > 0 s, got {flush_interval_s}")
        self.path = Path(path)
        if self.path.exists() and not overwrite:
            raise DataError(f"{self.path}: already exists (pass overwrite=True to replace it)")
        self.path.parent.mkdir(parents=True, exist_ok=True)

        self.image_format = image_format
        self.jpeg_quality = int(jpeg_quality)
        self.png_compression = int(png_compression)
        self.depth_format = depth_format
        self.flush_every = int(flush_every)
        self.flush_interval_s = float(flush_interval_s)
        self.fsync = bool(fsync)
        self.tf = bool(tf)
        self.tracker_frame = str(tracker_frame)
        self.camera_frame = str(camera_frame)

        self._lock = threading.Lock()
        self._schema_ids: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}  # topic -> (channel id, schema name)
        self._sequence: dict[str, int] = {}
        self._messages = 0
        self._flushed = 0
        self._last_flush = time.monotonic()
        self._closed = False
        self._depth_range_warned = False

        self._file = open(self.path, "wb")
        try:
            from endoar import __version__ as _version
        except ImportError:  # pragma: no cover
            _version = "unknown"
        self._writer = mcap.writer.Writer(
            self._file, chunk_size=int(chunk_size), compression=comp[compression], enable_crcs=True
        )
        self._writer.start(profile="", library=f"endoar {_version}")
        self._writer.add_metadata(
            "endoar.clock",
            {
                "log_time": "host monotonic clock, ns (time.monotonic_ns)",
                "monotonic_ns_at_start": str(time.monotonic_ns()),
                "wall_ns_at_start": str(time.time_ns()),
            },
        )
        if metadata:
            self._writer.add_metadata("endoar.session", {str(k): str(v) for k, v in metadata.items()})
        self._flush_locked()

    # -- context manager ------------------------------------------------------------------------------------------
    def __enter__(self) -> "McapRecorder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- state ----------------------------------------------------------------------------------------------------
    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def messages_written(self) -> int:
        """Messages handed to the writer so far."""
        return self._messages

    @property
    def messages_flushed(self) -> int:
        """Messages on disk (in the OS) for sure: they survive a SIGKILL from now on."""
        return self._flushed

    @property
    def bytes_written(self) -> int:
        """File size so far, bytes (excluding the chunk being built)."""
        return self._file.tell() if not self._closed else self.path.stat().st_size

    # -- low level ------------------------------------------------------------------------------------------------
    def _channel_locked(self, topic: str, schema_name: str, schema: dict | None) -> int:
        known = self._channels.get(topic)
        if known is not None:
            if known[1] != schema_name:
                raise DataError(f"topic {topic!r}: already recorded with schema {known[1]!r}, got {schema_name!r}")
            return known[0]
        sid = self._schema_ids.get(schema_name)
        if sid is None:
            if schema is None:
                schema = SCHEMAS.get(schema_name, {"title": schema_name, "type": "object"})
            sid = self._writer.register_schema(
                name=schema_name, encoding="jsonschema", data=json.dumps(schema).encode("utf-8")
            )
            self._schema_ids[schema_name] = sid
        cid = self._writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        self._channels[topic] = (cid, schema_name)
        self._sequence[topic] = 0
        # The channel record lives in the chunk being built; a copy of the whole table goes in a metadata record
        # (written outside chunks, before that chunk), so the reader can decode later chunks if this one is damaged.
        self._writer.add_metadata(_CHANNEL_TABLE, {str(c): json.dumps([t, "json", n])
                                                   for t, (c, n) in self._channels.items()})
        return cid

    def _flush_locked(self) -> None:
        self._writer.flush()  # finishes the current chunk and flushes the Python buffer to the OS
        if self.fsync:
            os.fsync(self._file.fileno())
        self._flushed = self._messages
        self._last_flush = time.monotonic()

    def _add(self, topic: str, schema_name: str, payload: dict, t_ns: int, schema: dict | None = None) -> None:
        try:
            data = json.dumps(payload, separators=(",", ":"), allow_nan=False).encode("utf-8")
        except (TypeError, ValueError) as exc:
            raise DataError(f"topic {topic!r}: payload is not JSON-serialisable ({exc})") from None
        with self._lock:
            if self._closed:
                raise DataError(f"{self.path}: recorder is closed")
            cid = self._channel_locked(topic, schema_name, schema)
            seq = self._sequence[topic]
            self._sequence[topic] = seq + 1
            self._writer.add_message(channel_id=cid, log_time=t_ns, data=data, publish_time=t_ns, sequence=seq)
            self._messages += 1
            if (self._messages - self._flushed >= self.flush_every
                    or time.monotonic() - self._last_flush >= self.flush_interval_s):
                self._flush_locked()

    # -- public writers -------------------------------------------------------------------------------------------
    def write(self, item, schema_name: str | None = None, payload: Mapping | None = None, t_ns: int | None = None,
              *, schema: dict | None = None) -> None:
        """Write one record (Sink form) or one generic message.

        Forms:
            `write(record)`: a TrackingSample / VideoFrame / DepthFrame goes to its default topic.
            `write(topic, schema_name, payload, t_ns, schema=None)`: any JSON object `payload` on `topic`;
            `schema` is a JSON Schema dict (default: the known one for `schema_name`, else `{"type": "object"}`).
            NaN/inf become null, numpy arrays lists; a `timestamp` (sec/nsec of t_ns) is added if absent.

        Raises:
            DataError: unknown record type, bad t_ns, non-serialisable payload, topic reused with another schema.
        """
        if isinstance(item, TrackingSample):
            return self.write_tracking(item)
        if isinstance(item, VideoFrame):
            return self.write_video(item)
        if isinstance(item, DepthFrame):
            return self.write_depth(item)
        if isinstance(item, FBGSample):
            return self.write_fbg(item)
        if not isinstance(item, str):
            raise DataError(f"item: expected a TrackingSample, VideoFrame, DepthFrame or a topic name, got {type(item).__name__}")
        if not item.startswith("/"):
            raise DataError(f"topic: expected a name starting with '/', got {item!r}")
        if not schema_name:
            raise DataError(f"schema_name: required for topic {item!r}")
        if payload is None or not isinstance(payload, Mapping):
            raise DataError(f"payload: expected a dict for topic {item!r}, got {type(payload).__name__}")
        t = _check_t_ns(now_ns() if t_ns is None else t_ns)
        body = _sanitize(dict(payload))
        body.setdefault("timestamp", _stamp(t))
        self._add(item, schema_name, body, t, schema)

    def write_tracking(self, sample: TrackingSample, topic: str = TOPIC_TRACKING, *, tf: bool | None = None,
                       tf_suffix: str = "") -> None:
        """Record one TrackingSample on `topic` (and its OK tools on `/tf` if `tf`, default the recorder's)."""
        if not isinstance(sample, TrackingSample):
            raise DataError(f"sample: expected a TrackingSample, got {type(sample).__name__}")
        t = _check_t_ns(sample.t_ns, "sample.t_ns")
        tools = []
        for name, pose in sample.tools.items():
            tools.append({
                "name": str(name),
                "status": pose.status.value,
                "quality": _num(pose.quality),
                "tracker_from_tool": _matrix_list(pose.tracker_from_tool),
            })
        payload = {
            "timestamp": _stamp(t),
            "t_ns": t,
            "frame_number": int(sample.frame_number),
            "device_time_s": None if sample.device_time_s is None else _num(sample.device_time_s),
            "tools": tools,
        }
        self._add(topic, "endoar.TrackingSample", payload, t)
        if self.tf if tf is None else tf:
            self._write_tf(sample, t, tf_suffix)

    def _write_tf(self, sample: TrackingSample, t: int, suffix: str) -> None:
        names, mats = [], []
        for name, pose in sample.tools.items():
            if pose.ok and np.all(np.isfinite(pose.tracker_from_tool)):
                names.append(str(name))
                mats.append(pose.tracker_from_tool)
        if not names:
            return
        mats = np.stack(mats)
        quats = quat_xyzw_from_transform(mats)
        stamp = _stamp(t)
        transforms = []
        for name, m, q in zip(names, mats, quats):
            p = (m[:3, 3] * 1e-3).tolist()
            transforms.append({
                "timestamp": stamp,
                "parent_frame_id": self.tracker_frame,
                "child_frame_id": name + suffix,
                "translation": {"x": p[0], "y": p[1], "z": p[2]},
                "rotation": {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])},
            })
        self._add(TOPIC_TF, "foxglove.FrameTransforms", {"transforms": transforms}, t)

    def write_ground_truth(self, sample: TrackingSample, topic: str = TOPIC_GROUND_TRUTH) -> None:
        """Record a ground-truth TrackingSample (simulator truth); on `/tf` its tools are `<tool>_gt`."""
        self.write_tracking(sample, topic, tf_suffix="_gt")

    def write_video(self, frame: VideoFrame, topic: str = TOPIC_VIDEO, *, image_format: str | None = None) -> None:
        """Record one VideoFrame as a PNG/JPEG `foxglove.CompressedImage` (RGB (h, w, 3) or grey (h, w) uint8)."""
        if not isinstance(frame, VideoFrame):
            raise DataError(f"frame: expected a VideoFrame, got {type(frame).__name__}")
        fmt = image_format or self.image_format
        if fmt not in ("png", "jpeg"):
            raise DataError(f"image_format: expected 'png' or 'jpeg', got {fmt!r}")
        t = _check_t_ns(frame.t_ns, "frame.t_ns")
        data = _encode_image(frame.image, fmt, self.jpeg_quality, self.png_compression)
        payload = {
            "timestamp": _stamp(t),
            "frame_id": self.camera_frame,
            "format": fmt,
            "t_ns": t,
            "frame_number": int(frame.frame_number),
            "device_time_s": None if frame.device_time_s is None else _num(frame.device_time_s),
            "data": base64.b64encode(data).decode("ascii"),
        }
        self._add(topic, "foxglove.CompressedImage", payload, t)

    def write_depth(self, frame: DepthFrame, topic: str = TOPIC_DEPTH) -> None:
        """Record one DepthFrame ((h, w) mm, NaN invalid) as float32 RawImage or 16-bit PNG (recorder's depth_format)."""
        if not isinstance(frame, DepthFrame):
            raise DataError(f"frame: expected a DepthFrame, got {type(frame).__name__}")
        depth = np.asarray(frame.depth_mm)
        if depth.ndim != 2:
            raise ShapeError(f"frame.depth_mm: expected shape (h, w), got {depth.shape}")
        t = _check_t_ns(frame.t_ns, "frame.t_ns")
        h, w = depth.shape
        common = {
            "timestamp": _stamp(t),
            "frame_id": self.camera_frame,
            "t_ns": t,
            "frame_number": int(frame.frame_number),
            "source_t_ns": _check_t_ns(frame.source_t_ns, "frame.source_t_ns"),
        }
        if self.depth_format == "raw":
            raw = np.ascontiguousarray(depth, dtype="<f4").tobytes()
            payload = {**common, "width": w, "height": h, "encoding": "32FC1", "step": 4 * w,
                       "data": base64.b64encode(raw).decode("ascii")}
            self._add(topic, "foxglove.RawImage", payload, t)
            return
        d = depth.astype(np.float64)
        with np.errstate(invalid="ignore"):
            um = np.round(d * 1000.0)
            finite = np.isfinite(um)
            over = finite & (um > 65535)
            valid = finite & (um >= 1) & (um <= 65535)
        if np.any(over) and not self._depth_range_warned:
            logger.warning("depth above 65.535 mm stored as invalid (depth_format='png16_um'); use 'raw' for deep scenes")
            self._depth_range_warned = True
        u16 = np.where(valid, um, 0).astype(np.uint16)
        ok, buf = cv2.imencode(".png", u16, [cv2.IMWRITE_PNG_COMPRESSION, self.png_compression])
        if not ok:  # pragma: no cover
            raise DataError("depth: OpenCV could not encode a 16-bit PNG")
        payload = {**common, "format": "png", "depth_encoding": "png16_um",
                   "data": base64.b64encode(buf.tobytes()).decode("ascii")}
        self._add(topic, "foxglove.CompressedImage", payload, t)

    def write_fbg(self, sample: FBGSample, topic: str = TOPIC_FBG) -> None:
        """Record one FBGSample (wavelengths and shifts in pm; a lost peak is null)."""
        if not isinstance(sample, FBGSample):
            raise DataError(f"sample: expected an FBGSample, got {type(sample).__name__}")
        t = _check_t_ns(sample.t_ns, "sample.t_ns")
        self._add(topic, "endoar.FBGSample", {
            "timestamp": _stamp(t), "t_ns": t, "frame_number": int(sample.frame_number),
            "device_time_s": None if sample.device_time_s is None else _num(sample.device_time_s),
            "wavelength_pm": [_num(v) for v in sample.wavelength_pm], "shift_pm": [_num(v) for v in sample.shift_pm],
        }, t)

    def write_annotation(self, annotation: Mapping, t_ns: int | None = None, topic: str = TOPIC_ANNOTATIONS) -> None:
        """Record a free-form annotation (JSON object; numpy converted, NaN -> null) at `t_ns` (default now)."""
        if not isinstance(annotation, Mapping):
            raise DataError(f"annotation: expected a dict, got {type(annotation).__name__}")
        t = _check_t_ns(now_ns() if t_ns is None else t_ns)
        self._add(topic, "endoar.Annotation", {"timestamp": _stamp(t), "t_ns": t, "annotation": _sanitize(dict(annotation))}, t)

    def write_event(self, name: str, payload: Any = None, t_ns: int | None = None, *, level: str = "INFO",
                    topic: str = TOPIC_EVENTS) -> None:
        """Record a named event as a `foxglove.Log` message (shows in Foxglove's Log panel)."""
        if level not in _LOG_LEVELS:
            raise DataError(f"level: expected one of {list(_LOG_LEVELS)}, got {level!r}")
        t = _check_t_ns(now_ns() if t_ns is None else t_ns)
        body = _sanitize(payload)
        message = str(name) if body is None else f"{name} {json.dumps(body, separators=(',', ':'))}"
        self._add(topic, "foxglove.Log", {
            "timestamp": _stamp(t), "level": _LOG_LEVELS[level], "message": message, "name": "endoar",
            "file": "", "line": 0, "t_ns": t, "event": str(name), "payload": body,
        }, t)

    def flush(self) -> None:
        """Finish the current chunk and hand everything to the OS now (fsync too if `fsync`)."""
        with self._lock:
            if not self._closed:
                self._flush_locked()

    def close(self) -> None:
        """Write the summary (indexes, statistics) and footer, and close the file. Idempotent."""
        with self._lock:
            if self._closed:
                return
            try:
                self._writer.finish()
                self._file.flush()
                if self.fsync:
                    os.fsync(self._file.fileno())
            finally:
                self._file.close()
                self._closed = True
                self._flushed = self._messages
        logger.debug("%s: closed after %d messages", self.path, self._messages)


# ----------------------------------------------------------------------------------------------------------------
# Robust streaming reader
# ----------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class RecordedMessage:
    """One message of a recording, JSON-decoded.

    Attributes:
        topic: channel topic.
        schema_name: schema name ('' if none).
        t_ns: MCAP log time, ns (endoar: host monotonic t_ns of the record).
        payload: decoded JSON object (None for non-JSON channels, see `data`).
        sequence: per-topic sequence number.
        data: raw message bytes for non-JSON channels (else None).
    """

    topic: str
    schema_name: str
    t_ns: int
    payload: Any
    sequence: int = 0
    data: bytes | None = None


@dataclass(frozen=True)
class RecordingInfo:
    """Summary of a recording, computed by streaming it (works on truncated files)."""

    path: str
    n_messages: int
    topics: Mapping[str, int]  # topic -> message count
    schemas: Mapping[str, str]  # topic -> schema name
    t_first_ns: int | None
    t_last_ns: int | None
    complete: bool  # footer present: the recording was closed
    truncated: bool  # stopped at a torn or corrupt record
    metadata: Mapping[str, Mapping[str, str]] = field(default_factory=dict)
    corrupt_chunks: int = 0  # damaged chunks skipped (the chunks after them were read)

    @property
    def duration_s(self) -> float:
        if self.t_first_ns is None or self.t_last_ns is None:
            return 0.0
        return (self.t_last_ns - self.t_first_ns) / _NS

    def to_dict(self) -> dict:
        return {
            "path": self.path,
            "n_messages": self.n_messages,
            "topics": dict(self.topics),
            "schemas": dict(self.schemas),
            "t_first_ns": self.t_first_ns,
            "t_last_ns": self.t_last_ns,
            "duration_s": self.duration_s,
            "complete": self.complete,
            "truncated": self.truncated,
            "corrupt_chunks": self.corrupt_chunks,
            "metadata": {k: dict(v) for k, v in self.metadata.items()},
        }


# Input limits (docs/security.md, "Files"). A crafted file must not exhaust memory or CPU: every size the file
# claims is checked against these before anything is allocated, decompression is bounded, and going over
# a limit is a DataError (one line, CLI exit 2), never a MemoryError or a minutes-long loop.
MAX_RECORD_BYTES = 256 << 20  # one record read into memory (a chunk, or a message outside chunks)
MAX_CHUNK_BYTES = 256 << 20  # one chunk, decompressed, absolute
CHUNK_FREE_BYTES = 64 << 20  # a chunk may always expand to this much ...
MAX_CHUNK_RATIO = 1000  # ... and beyond it to at most this many times its compressed size
FILE_FREE_BYTES = 512 << 20  # all chunks of a file together may expand to this much ...
MAX_FILE_RATIO = 1000  # ... and beyond it to at most this many times the file size
MESSAGES_FREE = 200_000  # messages in a file: at most this many ...
BYTES_PER_MESSAGE = 16  # ... or one per this many bytes of file, whichever is more
_ZSTD_MAX_WINDOW = 1 << 27  # zstd's default decoder window limit (128 MiB), set explicitly

_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
_OP_METADATA, _OP_DATA_END = 0x0C, 0x0F
_OPS_DATA = (_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE)  # records that may sit inside a chunk or outside
_OPS_SKIPPED = {0x07, 0x08, 0x09, 0x0A, 0x0B, 0x0D, 0x0E}  # indexes, attachments, statistics, summary offsets
_RESYNC_BYTES = re.compile(b"[\\x06\\x0f]")
_CHANNEL_TABLE = "endoar.channels"  # metadata record: the channel table, outside chunks (recovery of later chunks)


class _Corrupt(Exception):
    """A record whose content does not parse or does not match its CRC."""


class _Cursor:
    """Bounded little-endian reader over a bytes-like object; running past `end` raises _Corrupt."""

    __slots__ = ("buf", "pos", "end")

    def __init__(self, buf, pos: int = 0, end: int | None = None) -> None:
        self.buf, self.pos, self.end = buf, pos, len(buf) if end is None else end

    def take(self, n: int):
        if n < 0 or self.pos + n > self.end:
            raise _Corrupt(f"field of {n} bytes runs past its record ({self.end - self.pos} left)")
        out = self.buf[self.pos: self.pos + n]
        self.pos += n
        return out

    def num(self, fmt: str, size: int) -> int:
        if self.pos + size > self.end:
            raise _Corrupt(f"record ends inside a {size}-byte field")
        (v,) = struct.unpack_from(fmt, self.buf, self.pos)
        self.pos += size
        return v

    def u16(self) -> int:
        return self.num("<H", 2)

    def u32(self) -> int:
        return self.num("<I", 4)

    def u64(self) -> int:
        return self.num("<Q", 8)

    def text(self) -> str:
        raw = self.take(self.u32())
        try:
            return bytes(raw).decode("utf-8")
        except UnicodeDecodeError:
            raise _Corrupt("string is not UTF-8") from None

    def mapping(self) -> dict[str, str]:
        n = self.u32()
        sub = _Cursor(self.buf, self.pos, self.pos + n)
        if sub.end > self.end:
            raise _Corrupt(f"map of {n} bytes runs past its record")
        out = {}
        while sub.pos < sub.end:
            k = sub.text()
            out[k] = sub.text()
        self.pos = sub.end
        return out


@dataclass(frozen=True)
class _Channel:
    topic: str
    encoding: str
    schema_id: int
    schema_name: str | None = None  # known directly (endoar.channels table) or looked up by schema_id


def _decompress(compression: str, data, limit: int):
    """Decompress a chunk's records, producing at most `limit + 1` bytes (so `> limit` means "too big")."""
    if compression == "":
        return data
    if compression == "zstd":
        import zstandard

        buf = bytearray(limit + 1)  # the claim was checked against the limits: one allocation, no regrowth
        view, got = memoryview(buf), 0
        try:
            dctx = zstandard.ZstdDecompressor(max_window_size=_ZSTD_MAX_WINDOW)
            with dctx.stream_reader(data) as reader:
                while got <= limit:
                    n = reader.readinto(view[got: got + (1 << 20)])
                    if not n:
                        break
                    got += n
        except zstandard.ZstdError as exc:
            raise _Corrupt(f"zstd: {exc}") from None
        return view[:got]
    if compression == "lz4":
        import lz4.frame

        try:
            return lz4.frame.LZ4FrameDecompressor().decompress(bytes(data), max_length=limit + 1)
        except RuntimeError as exc:
            raise _Corrupt(f"lz4: {exc}") from None
    raise _Corrupt(f"unknown chunk compression {compression[:20]!r}")


class _Scanner:
    """Walk an MCAP file record by record, recovering chunk by chunk.

    A chunk that does not decompress, fails its CRC or holds malformed records is skipped and counted
    (`corrupt_chunks`); a record header that cannot be right (unknown opcode, length past the end) starts a
    resynchronisation: the next position that holds a self-consistent chunk header. Only when nothing valid
    follows is the file taken as truncated there.
    """

    def __init__(self, path: Path, f, size: int, status: dict, strict: bool) -> None:
        self.path, self.f, self.size, self.status, self.strict = path, f, size, status, strict
        self.chunk_budget_total = max(FILE_FREE_BYTES, MAX_FILE_RATIO * size)
        self.message_budget = max(MESSAGES_FREE, size // BYTES_PER_MESSAGE)
        self.decompressed = 0
        self.messages = 0

    # -- low level --------------------------------------------------------------------------------------------
    def read(self, offset: int, n: int) -> bytes:
        self.f.seek(offset)
        return self.f.read(n)

    def corrupt(self, offset: int, why: str) -> None:
        self.status["corrupt_chunks"] += 1
        if self.strict:
            raise DataError(f"{self.path}: corrupt chunk at offset {offset} ({why})")
        logger.warning("%s: corrupt record at offset %d skipped (%s)", self.path, offset, why)

    def chunk_header_ok(self, q: int) -> bool:
        """Cheap check that a chunk record starts at q: its two length fields agree and the compression is known."""
        head = self.read(q, 9 + 32)
        if len(head) < 41 or head[0] != _OP_CHUNK:
            return False
        length = struct.unpack_from("<Q", head, 1)[0]
        if length < 40 or q + 9 + length > self.size:
            return False
        clen = struct.unpack_from("<I", head, 9 + 28)[0]
        if clen > 8:
            return False
        rest = self.read(q + 41, clen + 8)
        if len(rest) < clen + 8 or rest[:clen] not in (b"", b"zstd", b"lz4"):
            return False
        return struct.unpack_from("<Q", rest, clen)[0] == length - 40 - clen

    def resync(self, start: int) -> int | None:
        """First offset >= start where a self-consistent chunk header or the data-end record starts, else None."""
        block = 1 << 20
        q = start
        while q < self.size:
            window = self.read(q, block)
            for m in _RESYNC_BYTES.finditer(window):
                h, byte = m.start(), window[m.start()]
                if byte == _OP_CHUNK and self.chunk_header_ok(q + h):
                    return q + h
                if byte == _OP_DATA_END and q + h + 13 <= self.size and self.read(q + h + 1, 8) == struct.pack("<Q", 4):
                    return q + h
            q += block
        return None

    # -- chunks -----------------------------------------------------------------------------------------------
    def chunk_records(self, body: bytes, offset: int):
        """The decompressed, CRC-checked records of a chunk; _Corrupt if damaged, DataError over a limit."""
        cur = _Cursor(body)
        cur.u64(), cur.u64()  # message start / end time
        declared = cur.u64()
        crc = cur.u32()
        compression = cur.text()
        n = cur.u64()
        if n != cur.end - cur.pos:
            raise _Corrupt(f"records length {n} does not match the chunk record ({cur.end - cur.pos} bytes)")
        data = memoryview(body)[cur.pos: cur.end]
        allowed = min(MAX_CHUNK_BYTES, max(CHUNK_FREE_BYTES, MAX_CHUNK_RATIO * len(body)),
                      self.chunk_budget_total - self.decompressed)
        if declared > allowed:
            if declared > MAX_CHUNK_BYTES or declared > max(CHUNK_FREE_BYTES, MAX_CHUNK_RATIO * len(body)):
                raise DataError(f"{self.path}: chunk at offset {offset} claims {declared} bytes uncompressed from "
                                f"{len(body)} (limit {min(MAX_CHUNK_BYTES, max(CHUNK_FREE_BYTES, MAX_CHUNK_RATIO * len(body)))}"
                                f" bytes per chunk); crafted or corrupt, refused")
            raise DataError(f"{self.path}: chunks decompress to more than {self.chunk_budget_total} bytes in all "
                            f"(limit: max({FILE_FREE_BYTES}, {MAX_FILE_RATIO} x the file's {self.size} bytes)); refused")
        out = _decompress(compression, data, declared)
        self.decompressed += len(out)
        if len(out) != declared:
            raise _Corrupt(f"decompresses to {'more than ' if len(out) > declared else ''}"
                           f"{min(len(out), declared + 1) - (1 if len(out) > declared else 0)} bytes, "
                           f"the header says {declared}")
        if crc != 0 and zlib.crc32(out) != crc:
            raise _Corrupt("CRC of the uncompressed records does not match")
        return out

    def count_message(self) -> None:
        self.messages += 1
        if self.messages > self.message_budget:
            raise DataError(f"{self.path}: more than {self.message_budget} messages (limit: max({MESSAGES_FREE}, "
                            f"one per {BYTES_PER_MESSAGE} bytes of the file's {self.size}); refused")


def _parse_schema(cur: _Cursor) -> tuple[int, str]:
    sid = cur.u16()
    name = cur.text()
    cur.text()  # encoding
    cur.take(cur.u32())  # schema data
    return sid, name


def _parse_channel(cur: _Cursor) -> tuple[int, _Channel]:
    cid = cur.u16()
    sid = cur.u16()
    topic = cur.text()
    enc = cur.text()
    cur.mapping()
    return cid, _Channel(topic, enc, sid)


def _parse_message(cur: _Cursor) -> tuple[int, int, int, bytes]:
    cid = cur.u16()
    seq = cur.u32()
    log_time = cur.u64()
    cur.u64()  # publish time
    return cid, seq, log_time, bytes(cur.take(cur.end - cur.pos))


def _read_summary_channels(scan: _Scanner, schemas: dict, channels: dict) -> None:
    """Channels and schemas of a closed file's summary section, so that chunks after a corrupt one still decode."""
    size = scan.size
    if size < 8 + 9 + 20 + 8:
        return
    tail = scan.read(size - 37, 37)
    if len(tail) != 37 or tail[29:] != _MCAP_MAGIC or tail[0] != _OP_FOOTER or struct.unpack_from("<Q", tail, 1)[0] != 20:
        return
    start = struct.unpack_from("<Q", tail, 9)[0]
    end = size - 37
    if not 8 <= start < end or end - start > MAX_RECORD_BYTES:
        return
    blob = scan.read(start, end - start)
    pos, found_s, found_c = 0, {}, {}
    try:
        while pos + 9 <= len(blob):
            op, length = struct.unpack_from("<BQ", blob, pos)
            if pos + 9 + length > len(blob):
                return
            cur = _Cursor(blob, pos + 9, pos + 9 + length)
            if op == _OP_SCHEMA:
                sid, name = _parse_schema(cur)
                found_s[sid] = name
            elif op == _OP_CHANNEL:
                cid, ch = _parse_channel(cur)
                found_c[cid] = ch
            pos += 9 + length
    except _Corrupt:
        return
    schemas.update(found_s)
    channels.update(found_c)


def _channel_table(meta: Mapping[str, str]) -> dict[int, _Channel]:
    out = {}
    for k, v in meta.items():
        try:
            topic, enc, schema_name = json.loads(v)
            out[int(k)] = _Channel(str(topic), str(enc), -1, str(schema_name))
        except (ValueError, TypeError):
            continue
    return out


def _iter(path, topics, strict: bool, status: dict) -> Iterator[RecordedMessage]:
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: file not found")
    wanted = None if topics is None else {topics} if isinstance(topics, str) else set(topics)
    status.update(complete=False, truncated=False, corrupt_chunks=0, skipped_messages=0, n=0, metadata={})
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        head = f.read(len(_MCAP_MAGIC))
        if head != _MCAP_MAGIC:
            if len(head) < len(_MCAP_MAGIC) and _MCAP_MAGIC.startswith(head):
                status["truncated"] = True
                if strict:
                    raise DataError(f"{path}: truncated before the MCAP header ({len(head)} bytes)")
                logger.warning("%s: empty recording (%d bytes, killed before the header?)", path, len(head))
                return
            raise DataError(f"{path}: not an MCAP file (magic {head[:8]!r})")
        scan = _Scanner(path, f, size, status, strict)
        schemas: dict[int, str] = {}
        channels: dict[int, _Channel] = {}
        _read_summary_channels(scan, schemas, channels)

        def message(cid: int, seq: int, log_time: int, data: bytes) -> RecordedMessage | None:
            scan.count_message()
            ch = channels.get(cid)
            if ch is None:
                if status["corrupt_chunks"] == 0:
                    raise DataError(f"{path}: message on unknown channel {cid}")
                status["skipped_messages"] += 1  # its channel was defined in a corrupt chunk
                return None
            if wanted is not None and ch.topic not in wanted:
                return None
            name = ch.schema_name if ch.schema_name is not None else schemas.get(ch.schema_id, "")
            if ch.encoding == "json":
                try:
                    payload = json.loads(data)
                except ValueError as exc:
                    raise DataError(f"{path}: topic {ch.topic!r} seq {seq}: bad JSON ({exc})") from None
                return RecordedMessage(ch.topic, name, log_time, payload, seq)
            return RecordedMessage(ch.topic, name, log_time, None, seq, data)

        def data_record(op: int, cursor: _Cursor):
            """A message, channel or schema record, inside a chunk or not: the message (or None), tables updated."""
            if op == _OP_MESSAGE:
                return message(*_parse_message(cursor))
            if op == _OP_CHANNEL:
                cid, ch = _parse_channel(cursor)
                channels[cid] = ch
            else:
                sid, name = _parse_schema(cursor)
                schemas[sid] = name
            return None

        pos = len(_MCAP_MAGIC)
        why_end = None
        while True:
            hdr = scan.read(pos, 9)
            if len(hdr) < 9:
                why_end = ("no footer: the recording was not closed (killed?)" if not hdr
                           else f"torn record header at offset {pos}")
                break
            op, length = struct.unpack("<BQ", hdr)
            body_at = pos + 9
            known = op in (_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_METADATA,
                           _OP_DATA_END) or op in _OPS_SKIPPED or op >= 0x80
            if not known or length > size - body_at:
                nxt = scan.resync(pos + 1)
                if nxt is None:
                    why_end = (f"record at offset {pos} runs past the end of the file" if known
                               else f"unreadable record at offset {pos} (opcode {op:#04x})")
                    break
                scan.corrupt(pos, f"opcode {op:#04x}, length {length}; resumed at offset {nxt}")
                pos = nxt
                continue
            if op in _OPS_SKIPPED or op >= 0x80 or op == _OP_HEADER:
                pos = body_at + length
                continue
            if length > MAX_RECORD_BYTES:
                raise DataError(f"{path}: record at offset {pos} is {length} bytes (limit {MAX_RECORD_BYTES}); refused")
            body = scan.read(body_at, length)
            cur = _Cursor(body)
            try:
                if op == _OP_CHUNK:
                    try:
                        data = scan.chunk_records(body, pos)
                    except _Corrupt as exc:
                        lengths_agree = scan.chunk_header_ok(pos)
                        nxt = body_at + length if lengths_agree else scan.resync(pos + 1)
                        scan.corrupt(pos, str(exc))
                        if nxt is None:
                            why_end = f"nothing readable after the corrupt chunk at offset {pos}"
                            break
                        pos = nxt
                        continue
                    inner, icur = 0, None
                    view = memoryview(data)
                    try:
                        while inner < len(data):
                            if inner + 9 > len(data):
                                raise _Corrupt("torn record inside the chunk")
                            iop, ilen = struct.unpack_from("<BQ", view, inner)
                            if ilen > len(data) - inner - 9:
                                raise _Corrupt(f"record inside the chunk runs past it (length {ilen})")
                            icur = _Cursor(view, inner + 9, inner + 9 + ilen)
                            if iop in _OPS_DATA:
                                msg = data_record(iop, icur)
                                if msg is not None:
                                    status["n"] += 1
                                    yield msg
                            elif iop < 0x80:
                                raise _Corrupt(f"opcode {iop:#04x} inside a chunk")
                            inner += 9 + ilen
                    except _Corrupt as exc:
                        scan.corrupt(pos, str(exc))
                    finally:
                        data = view = icur = None  # free this chunk before the next is decompressed
                elif op in _OPS_DATA:
                    msg = data_record(op, cur)
                    if msg is not None:
                        status["n"] += 1
                        yield msg
                elif op == _OP_METADATA:
                    name = cur.text()
                    meta = cur.mapping()
                    if name == _CHANNEL_TABLE:
                        for cid, ch in _channel_table(meta).items():
                            channels.setdefault(cid, ch)
                    else:
                        status["metadata"][name] = meta
                elif op == _OP_FOOTER:
                    if scan.read(body_at + length, len(_MCAP_MAGIC)) == _MCAP_MAGIC:
                        status["complete"] = True
                    else:
                        why_end = "footer without the closing magic"
                    break
            except _Corrupt as exc:
                scan.corrupt(pos, str(exc))
            pos = body_at + length
        if why_end is not None:
            status["truncated"] = True
            if strict:
                raise DataError(f"{path}: recording ends early ({why_end})")
            logger.warning("%s: recording ends early (%s); returning the %d messages before it", path, why_end, status["n"])
        if status["corrupt_chunks"]:
            logger.warning("%s: %d corrupt chunk(s) skipped; %d messages read, %d on lost channels skipped", path,
                           status["corrupt_chunks"], status["n"], status["skipped_messages"])


def iter_messages(path, topics: Iterable[str] | str | None = None, *, strict: bool = False,
                  status: dict | None = None) -> Iterator[RecordedMessage]:
    """Stream the messages of an MCAP file in file (write) order, tolerating a missing summary/footer.

    Recovery is chunk by chunk: a corrupt chunk (bad CRC, undecodable, malformed records) is skipped and the
    chunks after it are read; a torn end stops the stream with everything before it.

    Args:
        path: .mcap file, complete or cut short (a killed recorder, a partial copy).
        topics: only these topics (default all).
        strict: raise DataError at a truncated end or a corrupt chunk instead of logging a warning.
        status: if a dict, filled while streaming with `complete` (footer read), `truncated` (the file ends
            early), `corrupt_chunks` (damaged records skipped), `skipped_messages` (messages whose channel was
            lost with a corrupt chunk) and `n` (messages yielded).

    Raises:
        DataError: not a file, not MCAP, a message on an unknown channel, bad JSON, a size over the input limits
            (`MAX_CHUNK_BYTES` ...; docs/security.md, "Files"), or truncation/corruption if strict.
    """
    return _iter(path, topics, strict, {} if status is None else status)


def recording_info(path) -> RecordingInfo:
    """Count messages per topic, time range and completeness by streaming the whole file."""
    status: dict = {}
    counts: dict[str, int] = {}
    schemas: dict[str, str] = {}
    first = last = None
    for m in _iter(path, None, False, status):
        counts[m.topic] = counts.get(m.topic, 0) + 1
        schemas.setdefault(m.topic, m.schema_name)
        first = m.t_ns if first is None else min(first, m.t_ns)
        last = m.t_ns if last is None else max(last, m.t_ns)
    return RecordingInfo(str(path), sum(counts.values()), counts, schemas, first, last,
                         bool(status.get("complete")), bool(status.get("truncated")), status.get("metadata", {}),
                         int(status.get("corrupt_chunks", 0)))


# ----------------------------------------------------------------------------------------------------------------
# Decoding into records
# ----------------------------------------------------------------------------------------------------------------


def _tracking_from_payload(p: Mapping, where: str) -> TrackingSample:
    try:
        tools = {}
        for t in p["tools"]:
            vals = t["tracker_from_tool"]
            if vals is None:
                m = np.full((4, 4), np.nan)
            else:
                if len(vals) != 16:
                    raise ValueError(f"tracker_from_tool has {len(vals)} numbers, expected 16")
                m = np.array([np.nan if v is None else v for v in vals], dtype=np.float64).reshape(4, 4)
            q = t.get("quality")
            tools[str(t["name"])] = ToolPose(m, ToolStatus(t["status"]), float("nan") if q is None else float(q))
        dev = p.get("device_time_s")
        return TrackingSample(int(p["t_ns"]), int(p["frame_number"]), tools, None if dev is None else float(dev))
    except (KeyError, TypeError, ValueError) as exc:
        raise DataError(f"{where}: malformed endoar.TrackingSample ({type(exc).__name__}: {exc})") from None


def _fbg_from_payload(p: Mapping, where: str) -> FBGSample:
    try:
        wl = [np.nan if v is None else float(v) for v in p["wavelength_pm"]]
        shift = [np.nan if v is None else float(v) for v in p["shift_pm"]]
        if len(wl) != len(shift) or not wl:
            raise ValueError(f"{len(wl)} wavelengths and {len(shift)} shifts")
        if not all(math.isfinite(v) or math.isnan(v) for v in wl + shift):
            raise ValueError("infinite wavelength or shift")
        dev = p.get("device_time_s")
        return FBGSample(int(p["t_ns"]), int(p["frame_number"]), wl, shift, None if dev is None else float(dev))
    except (KeyError, TypeError, ValueError) as exc:
        raise DataError(f"{where}: malformed endoar.FBGSample ({type(exc).__name__}: {exc})") from None


def _int_or(p: Mapping, key: str, default: int) -> int:
    v = p.get(key)
    return default if v is None else int(v)


def decode_message(msg: RecordedMessage) -> TrackingSample | VideoFrame | DepthFrame | RecordedMessage:
    """Turn a recorded message into its record type; messages of other schemas are returned unchanged.

    endoar.TrackingSample -> TrackingSample; foxglove.CompressedImage -> VideoFrame (DepthFrame when it carries
    `depth_encoding: png16_um`); foxglove.RawImage 32FC1 -> DepthFrame, rgb8/bgr8/mono8 -> VideoFrame.
    Messages from other writers (no endoar extras) take t_ns = log time and frame_number = sequence.

    Raises:
        DataError: a known schema with malformed content (missing fields, undecodable image, wrong size).
    """
    where = f"topic {msg.topic!r} seq {msg.sequence}"
    p = msg.payload
    if msg.schema_name == "endoar.TrackingSample":
        return _tracking_from_payload(p, where)
    if msg.schema_name == "endoar.FBGSample":
        return _fbg_from_payload(p, where)
    if msg.schema_name not in ("foxglove.CompressedImage", "foxglove.RawImage") or not isinstance(p, Mapping):
        return msg
    try:
        t = _int_or(p, "t_ns", msg.t_ns)
        fn = _int_or(p, "frame_number", msg.sequence)
        dev = p.get("device_time_s")
        data = _b64decode(p["data"], where)
        if msg.schema_name == "foxglove.CompressedImage":
            if p.get("depth_encoding") == "png16_um":
                u16 = _decode_image(data, where)
                if u16.dtype != np.uint16 or u16.ndim != 2:
                    raise DataError(f"{where}: png16_um depth must be a 16-bit grey PNG, got {u16.dtype} {u16.shape}")
                depth = u16.astype(np.float32) / np.float32(1000.0)
                depth[u16 == 0] = np.nan
                return DepthFrame(t, fn, depth, _int_or(p, "source_t_ns", t))
            img = _decode_image(data, where)
            return VideoFrame(t, fn, img, None if dev is None else float(dev))
        w, h, enc = int(p["width"]), int(p["height"]), str(p["encoding"])
        step = int(p.get("step") or 0)
        layouts = {"32FC1": ("<f4", 1), "rgb8": ("u1", 3), "bgr8": ("u1", 3), "mono8": ("u1", 1), "8UC1": ("u1", 1),
                   "8UC3": ("u1", 3), "16UC1": ("<u2", 1), "mono16": ("<u2", 1)}
        if enc not in layouts:
            raise DataError(f"{where}: RawImage encoding {enc!r} not supported (expected one of {sorted(layouts)})")
        dtype, c = layouts[enc]
        row = w * c * np.dtype(dtype).itemsize
        step = step or row
        if step < row or len(data) < step * h:
            raise DataError(f"{where}: RawImage {w}x{h} {enc} needs {step * h} bytes (step {step}), got {len(data)}")
        rows = np.frombuffer(data[: step * h], dtype=np.uint8).reshape(h, step)[:, :row]
        arr = np.ascontiguousarray(rows).view(dtype).reshape((h, w, c) if c > 1 else (h, w)).copy()
        if enc in ("32FC1", "16UC1", "mono16"):
            depth = arr.astype(np.float32)
            if enc != "32FC1":  # uint16 depth in mm, 0 invalid (ROS convention)
                depth[arr == 0] = np.nan
            return DepthFrame(t, fn, depth, _int_or(p, "source_t_ns", t))
        if enc == "bgr8":
            arr = arr[..., ::-1].copy()
        return VideoFrame(t, fn, arr, None if dev is None else float(dev))
    except (KeyError, TypeError, ValueError) as exc:
        if isinstance(exc, DataError):
            raise
        raise DataError(f"{where}: malformed {msg.schema_name} ({type(exc).__name__}: {exc})") from None


def _read_typed(path, topic: str, cls, kind: str, strict: bool) -> list:
    out = []
    for m in iter_messages(path, [topic], strict=strict):
        rec = decode_message(m)
        if not isinstance(rec, cls):
            raise DataError(f"{path}: topic {topic!r} holds {m.schema_name!r} messages, not {kind}")
        out.append(rec)
    return out


def read_tracking(path, topic: str = TOPIC_TRACKING, *, strict: bool = False) -> list[TrackingSample]:
    """All TrackingSamples of `topic` in file order (a truncated file gives those before the cut)."""
    return _read_typed(path, topic, TrackingSample, "tracking samples", strict)


def read_video(path, topic: str = TOPIC_VIDEO, *, strict: bool = False) -> list[VideoFrame]:
    """All VideoFrames of `topic` (decoded; holds every image in memory, use McapReplay to stream)."""
    return _read_typed(path, topic, VideoFrame, "video frames", strict)


def read_depth(path, topic: str = TOPIC_DEPTH, *, strict: bool = False) -> list[DepthFrame]:
    """All DepthFrames of `topic` (decoded)."""
    return _read_typed(path, topic, DepthFrame, "depth frames", strict)


def read_fbg(path, topic: str = TOPIC_FBG, *, strict: bool = False) -> list[FBGSample]:
    """All FBGSamples of `topic` in file order."""
    return _read_typed(path, topic, FBGSample, "FBG samples", strict)


# ----------------------------------------------------------------------------------------------------------------
# Replay Source
# ----------------------------------------------------------------------------------------------------------------


class McapReplay:
    """Replay a recording as a Source of TrackingSample / VideoFrame / DepthFrame records.

        with McapReplay("session.mcap", topics=["/tracking"], speed=1.0) as src:
            for sample in src:
                ...

    Records come in file (write) order. With `speed` set they are paced: record k is released at
    `start + (t_k - t_0) / speed` on the host monotonic clock, and (with `rebase`, default when pacing)
    its `t_ns` (and a DepthFrame's `source_t_ns`) is re-based to that release time, so downstream
    latency and staleness checks see live-looking times. `speed=None` replays as fast as possible with
    the recorded t_ns. Messages of topics with other schemas are yielded as `RecordedMessage`.

    Args:
        path: .mcap file (may be truncated).
        topics: topics to replay (default `/tracking`, `/video`, `/depth`); None for all.
        speed: replay speed factor (> 0), or None for as fast as possible.
        rebase: re-base t_ns to the release time (default: True when `speed` is set).
        strict: raise DataError at a truncated end instead of stopping there.

    Raises:
        DataError: missing or non-MCAP file, speed <= 0.
    """

    def __init__(self, path, topics: Iterable[str] | None = DEFAULT_REPLAY_TOPICS, speed: float | None = None,
                 rebase: bool | None = None, *, strict: bool = False) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise DataError(f"{self.path}: file not found")
        with open(self.path, "rb") as f:
            head = f.read(len(_MCAP_MAGIC))
        if head != _MCAP_MAGIC and not (len(head) < len(_MCAP_MAGIC) and _MCAP_MAGIC.startswith(head)):
            raise DataError(f"{self.path}: not an MCAP file (magic {head!r})")
        if speed is not None:
            speed = float(speed)
            if not (speed > 0 and math.isfinite(speed)):
                raise DataError(f"speed: expected a finite factor > 0 or None, got {speed}")
        self.topics = None if topics is None else [topics] if isinstance(topics, str) else list(topics)
        self.speed = speed
        self.rebase = (speed is not None) if rebase is None else bool(rebase)
        if self.rebase and speed is None:
            raise DataError("rebase: needs a speed (release times are only defined when pacing)")
        self.strict = strict
        self.status: dict = {}  # filled while iterating: complete, truncated, corrupt_chunks (see iter_messages)
        self._stop = threading.Event()

    def __enter__(self) -> "McapReplay":
        self._stop.clear()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def stop(self) -> None:
        """Make a running iteration end at its next record (thread-safe)."""
        self._stop.set()

    @property
    def truncated(self) -> bool:
        """The last iteration reached a torn end (no footer: killed recorder, partial copy)."""
        return bool(self.status.get("truncated"))

    @property
    def corrupt_chunks(self) -> int:
        """Corrupt chunks the last iteration skipped (the chunks after them were replayed)."""
        return int(self.status.get("corrupt_chunks", 0))

    def __iter__(self) -> Iterator[TrackingSample | VideoFrame | DepthFrame | RecordedMessage]:
        self._stop.clear()
        t0 = start = None
        self.status = {}
        for msg in iter_messages(self.path, self.topics, strict=self.strict, status=self.status):
            if self._stop.is_set():
                return
            rec = decode_message(msg)
            if self.speed is not None:
                if t0 is None:
                    t0, start = msg.t_ns, now_ns()
                release = start + int(round((msg.t_ns - t0) / self.speed))
                delay = release - now_ns()
                if delay > 0 and self._stop.wait(delay / _NS):
                    return
                if self.rebase:
                    rec = _rebased(rec, lambda t: start + int(round((t - t0) / self.speed)))
            yield rec


def _rebased(rec, f):
    if isinstance(rec, DepthFrame):
        return replace(rec, t_ns=f(rec.t_ns), source_t_ns=f(rec.source_t_ns))
    if isinstance(rec, (TrackingSample, VideoFrame, RecordedMessage)):
        return replace(rec, t_ns=f(rec.t_ns))
    return rec  # pragma: no cover
