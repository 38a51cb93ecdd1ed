"""OpenIGTLink on the wire: the constants, the message stream parser (headers, CRC64, body limits), the
conversions between pyigtl messages and endoar values, and the small helpers the receiver and the senders share."""

from __future__ import annotations

import logging
import select
import socket
import struct
import threading
import time
from collections.abc import Mapping
from typing import Any, Literal

import numpy as np

try:
    import pyigtl
    from pyigtl.messages import CRC64, MessageBase
except ImportError as exc:  # pragma: no cover - depends on the environment
    raise ImportError("endoar.devices.igtl needs pyigtl: pip install pyigtl (extra endoar[igtl])") from exc

from endoar.errors import DeviceError
from endoar.streams.records import ToolPose, ToolStatus

logger = logging.getLogger(__name__)

DEFAULT_PORT = 18944  # the IANA port of OpenIGTLink; PLUS Server's and Slicer's default

#: RAS <- LPS (and LPS <- RAS): negate x and y. Left-multiply a transform whose parent frame is LPS.
RAS_FROM_LPS = np.diag([-1.0, -1.0, 1.0, 1.0])
RAS_FROM_LPS.setflags(write=False)

_HEADER = struct.Struct("> H 12s 20s II Q Q")  # version, type, device, sec, frac, body size, crc64
_HEADER_SIZE = MessageBase.IGTL_HEADER_SIZE  # 58
_DEVICE_NAME_BYTES = 20
_POINT_NAME_BYTES, _POINT_GROUP_BYTES = 64, 32
_DEFAULT_MAX_BODY = 256 * 1024 * 1024
_RECV_BYTES = 1 << 18
_POLL_S = 0.05  # socket poll period: bounds the reaction time to close() and to a silent peer
_COALESCE_NS = 2_000_000  # messages arriving within 2 ms of each other in one burst form one frame

Space = Literal["LPS", "RAS"]


# ---------------------------------------------------------------------------------------- helpers
class _RateLimitedLog:
    """WARNING-level logging that emits one line per key every `interval_s` and counts the rest."""

    def __init__(self, log: logging.Logger, interval_s: float = 5.0) -> None:
        self._log = log
        self._interval_s = interval_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self._lock = threading.Lock()

    def warning(self, key: str, msg: str, *args: Any) -> None:
        now = time.monotonic()
        with self._lock:
            last = self._last.get(key)
            if last is not None and now - last < self._interval_s:
                self._suppressed[key] = self._suppressed.get(key, 0) + 1
                return
            self._last[key] = now
            n = self._suppressed.pop(key, 0)
        if n:
            msg = msg + " (%d similar messages suppressed)"
            args = (*args, n)
        self._log.warning(msg, *args)


def _check_device_name(name: str, arg: str = "device_name") -> str:
    if not isinstance(name, str) or not name:
        raise DeviceError(f"{arg}: expected a non-empty str, got {name!r}")
    n = len(name.encode("utf8"))
    if n > _DEVICE_NAME_BYTES:
        raise DeviceError(f"{arg}: OpenIGTLink device names hold at most {_DEVICE_NAME_BYTES} bytes, got {n} ({name!r})")
    return name


def _check_space(space: str) -> str:
    if space not in ("LPS", "RAS"):
        raise DeviceError(f"space: expected 'LPS' or 'RAS', got {space!r}")
    return space


def _check_backoff(backoff_s) -> tuple[float, float]:
    lo, hi = (float(v) for v in backoff_s)
    if not (0 < lo <= hi):
        raise DeviceError(f"backoff_s: expected (min, max) with 0 < min <= max, got {tuple(backoff_s)}")
    return lo, hi


def _check_positive(value: float, name: str) -> float:
    v = float(value)
    if not v > 0:
        raise DeviceError(f"{name}: expected > 0 s, got {value!r}")
    return v


def status_from_plus(metadata: Mapping[str, str]) -> ToolStatus:
    """Tool status from a PLUS TRANSFORM message's metadata (OpenIGTLink v3 header).

    PLUS Server writes `TransformStatus` ("OK", "MISSING", "OUT_OF_VIEW", "OUT_OF_VOLUME", "REQ_TIMEOUT",
    "INVALID", ...) and `TransformValid`. OK -> OK, OUT_OF_VIEW / OUT_OF_VOLUME -> OUT_OF_VOLUME, any
    other status -> MISSING. Without metadata (v1 header, most other servers) the pose is OK.
    """
    status = str(metadata.get("TransformStatus", "")).strip().upper()
    if status:
        if status == "OK":
            return ToolStatus.OK
        if status in ("OUT_OF_VIEW", "OUT_OF_VOLUME"):
            return ToolStatus.OUT_OF_VOLUME
        return ToolStatus.MISSING
    valid = str(metadata.get("TransformValid", "")).strip().lower()
    if valid in ("0", "false", "no"):
        return ToolStatus.MISSING
    return ToolStatus.OK


def image_from_message(message) -> tuple[np.ndarray, np.ndarray]:
    """Pixels and geometry of a received pyigtl `ImageMessage` holding one slice.

    Returns:
        image: (h, w) or (h, w, c) array of the sent dtype (read-only view of the message body).
        ijk_to_world: (4, 4) float64, voxel index -> world (mm) in the message's coordinate system
            (`message.world_coordinate_system`, 'ras' for endoar senders).
    """
    img = np.asarray(message.image)
    if img.ndim >= 3 and img.shape[0] == 1:
        img = img[0]
    return img, np.asarray(message.ijk_to_world_matrix, dtype=np.float64)


def points_from_message(message) -> tuple[list[str], np.ndarray]:
    """Names and (N, 3) float64 positions (mm, the sender's world frame) of a pyigtl `PointMessage`."""
    pos = np.asarray(message.positions, dtype=np.float64).reshape(-1, 3)
    return list(message.names), pos


# ------------------------------------------------------------------------------------ wire framing
class _MessageStream:
    """Incremental OpenIGTLink framing: feed bytes, get decoded pyigtl messages.

    Protocol errors that make the byte stream unrecoverable (bad header version, absurd body size)
    raise DeviceError, after which the connection must be dropped. A message that fails its CRC, does
    not decode, or has a type pyigtl does not know is skipped and counted.
    """

    def __init__(self, max_body_bytes: int = _DEFAULT_MAX_BODY, verify_crc: bool = True) -> None:
        self._buf = bytearray()
        self._max_body = int(max_body_bytes)
        self._verify_crc = verify_crc
        self.n_bad = 0
        self.n_unknown = 0
        self.unknown_types: set[str] = set()

    def feed(self, data) -> list:
        self._buf += data
        out = []
        while len(self._buf) >= _HEADER_SIZE:
            header = bytes(self._buf[:_HEADER_SIZE])
            version, _typ, _dev, _s, _f, body_size, crc = _HEADER.unpack(header)
            if version not in (1, 2, 3):
                raise DeviceError(f"OpenIGTLink stream: header version must be 1..3, got {version} (stream out of sync?)")
            if body_size > self._max_body:
                raise DeviceError(f"OpenIGTLink stream: body size {body_size} B exceeds max_body_bytes={self._max_body}")
            end = _HEADER_SIZE + body_size
            if len(self._buf) < end:
                break
            body = bytes(self._buf[_HEADER_SIZE:end])
            del self._buf[:end]
            msg = self._decode(header, body, crc)
            if msg is not None:
                out.append(msg)
        return out

    def _decode(self, header: bytes, body: bytes, crc: int):
        try:
            fields = MessageBase.parse_header(header)
        except (UnicodeDecodeError, struct.error):
            self.n_bad += 1
            return None
        if self._verify_crc and CRC64(body) != crc:
            self.n_bad += 1
            return None
        msg = MessageBase.create_message(fields["message_type"])
        if msg is None:
            self.n_unknown += 1
            self.unknown_types.add(fields["message_type"])
            return None
        try:
            msg.unpack(fields, body)
        except Exception:  # pyigtl raises anything from struct.error to NotImplementedError
            self.n_bad += 1
            return None
        return msg


# ------------------------------------------------------------------------------------------ client
def _readable(sock: socket.socket) -> bool:
    try:
        r, _, _ = select.select([sock], [], [], 0)
    except (OSError, ValueError):
        return False
    return bool(r)


def _pose_from_transform_message(msg) -> ToolPose:
    matrix = np.asarray(msg.matrix, dtype=np.float64)
    status = status_from_plus(getattr(msg, "metadata", {}) or {})
    if matrix.shape != (4, 4) or not np.all(np.isfinite(matrix)):
        return ToolPose.missing()
    if status is ToolStatus.MISSING:
        return ToolPose.missing()  # PLUS sends an identity matrix with an invalid status
    return ToolPose(matrix, status)


class _Outgoing:
    """A message waiting in a device slot; packed once (lazily, in a sender thread) for all clients."""

    __slots__ = ("message", "_data", "_lock")

    def __init__(self, message) -> None:
        self.message = message
        self._data: bytes | None = None
        self._lock = threading.Lock()

    def data(self) -> bytes:
        if self._data is None:
            with self._lock:
                if self._data is None:
                    self._data = self.message.pack()
        return self._data


class _PointMessage(pyigtl.PointMessage):
    """pyigtl's PointMessage, plus an empty point list (0-byte body, valid per the POINT spec)."""

    def _pack_content(self):
        if self.positions is None or len(self.positions) == 0:
            return b""
        return super()._pack_content()


def _timestamp(timestamp_s: float | None) -> float:
    return time.time() if timestamp_s is None else float(timestamp_s)


