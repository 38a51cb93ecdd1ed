"""OpenIGTLink in and out: a tracker Source fed by PLUS Server (or any OpenIGTLink server), and senders
that push the scope pose, AR frames, depth maps and annotations to 3D Slicer.

The wire format (headers, CRC64, TRANSFORM / IMAGE / POINT bodies) comes from pyigtl's message classes.
The transport is our own: pyigtl's `OpenIGTLinkClient` / `OpenIGTLinkServer` do not notice a peer that
closes (an empty `recv` is read as "no message"), cannot detect a half-open peer, print tracebacks to
stderr, serve one client at a time, install SIGINT/SIGTERM handlers (which fails off the main thread),
and poll with 10 ms sleeps. Here every connection runs in a background thread, writes into latest-value
slots (`endoar.streams.latest.LatestValue`) and never raises into the pipeline.

Receiving (PLUS Server -> endoar):

    with IGTLTrackerSource("127.0.0.1", 18944, tools=["Stylus", "Reference"]) as source:
        for sample in source:          # TrackingSample; all-MISSING if nothing new within stale_s
            sample.pose("Stylus").tracker_from_tool

Sending (endoar -> 3D Slicer, OpenIGTLinkIF connector in client mode to localhost:18944):

    with IGTLServer(18944) as slicer:
        slicer.send_transform("ScopeToModel", model_from_scope)          # LPS model frame -> RAS
        slicer.send_image("Overlay", rgb_uint8)                          # volume node
        slicer.send_points("Annotations", ["tumour"], points_model_mm)  # markups node

Coordinates: endoar's model frame is LPS, Slicer's world is RAS; `ras_from_lps = diag(-1, -1, 1, 1)`
(its own inverse). Send calls take `space="LPS"` (default: converted to RAS before sending) or
`space="RAS"` (sent unchanged, e.g. raw tracker poses, which have no anatomical axes). Received
transforms are returned unchanged. See docs/slicer.md.

OpenIGTLink carries float32 matrices and point coordinates: a round trip is exact to float32
(relative error <= 6e-8, i.e. <= 3e-5 mm at 500 mm).
"""

from __future__ import annotations

import logging
import select
import socket
import struct
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any, Literal

import numpy as np

try:
    import pyigtl
    from pyigtl.messages import CRC64, MessageBase
except ImportError as exc:  # pragma: no cover - depends on the environment
    raise ImportError("endoar.devices.igtl needs pyigtl: pip install pyigtl (extra endoar[igtl])") from exc

from endoar.checks import check_shape
from endoar.errors import DeviceError, ShapeError
from endoar.streams.latest import LatestValue
from endoar.streams.records import DepthFrame, ToolPose, ToolStatus, TrackingSample, VideoFrame, now_ns

__all__ = [
    "DEFAULT_PORT",
    "RAS_FROM_LPS",
    "IGTLReceiver",
    "IGTLTrackerSource",
    "IGTLSender",
    "IGTLServer",
    "IGTLClientSender",
    "image_from_message",
    "points_from_message",
    "status_from_plus",
]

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
class IGTLReceiver:
    """OpenIGTLink client that keeps the latest message of every device, in a background thread.

    It connects to `host:port`, reconnects with exponential backoff after a refused connection, a
    socket error, a peer that closed, or a peer silent for more than `timeout_s` (half-open), and
    never raises from its thread. Received messages are pyigtl objects (`TransformMessage.matrix`,
    `ImageMessage.image`, `PointMessage.positions`, `.device_name`, `.timestamp`, `.metadata`),
    stored in one `LatestValue` per device with the host receive time; they survive reconnects.

    Args:
        host: server address.
        port: server port.
        timeout_s: silence after which the connection is presumed dead and re-opened, s.
        connect_timeout_s: TCP connect timeout, s.
        backoff_s: (first, max) wait between connection attempts, s; doubles after each failure,
            resets after a connection that delivered data.
        verify_crc: check each message's CRC64 (pyigtl does not); failing messages are dropped.
        max_body_bytes: larger bodies are a protocol error (drop the connection).
        on_batch: called from the receiver thread with [(message, t_ns), ...] for each burst of
            messages that arrived together (e.g. all tools of one PLUS frame).
        name: label in log messages.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        *,
        timeout_s: float = 2.0,
        connect_timeout_s: float = 1.0,
        backoff_s: tuple[float, float] = (0.05, 2.0),
        verify_crc: bool = True,
        max_body_bytes: int = _DEFAULT_MAX_BODY,
        on_batch: Callable[[list], None] | None = None,
        name: str = "igtl",
    ) -> None:
        if not (isinstance(port, int) and 0 < port < 65536):
            raise DeviceError(f"port: expected an int in 1..65535, got {port!r}")
        self.host = host
        self.port = port
        self.timeout_s = _check_positive(timeout_s, "timeout_s")
        self.connect_timeout_s = _check_positive(connect_timeout_s, "connect_timeout_s")
        self.backoff_s = _check_backoff(backoff_s)
        self.verify_crc = verify_crc
        self.max_body_bytes = int(max_body_bytes)
        self.name = name
        self._on_batch = on_batch
        self._slots: dict[str, LatestValue] = {}
        self._slots_lock = threading.Lock()
        self._any = LatestValue[str](f"{name}:any")  # doorbell: the device of the newest message
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._sock: socket.socket | None = None
        self._connected = threading.Event()
        self._status = "idle"
        self.reconnects = 0
        self.n_connections = 0
        self.n_messages = 0
        self.n_bad_messages = 0
        self.last_error: str | None = None
        self._warn = _RateLimitedLog(logger)

    # -- lifecycle
    def start(self) -> "IGTLReceiver":
        """Start the background connection thread (idempotent; a closed receiver cannot restart)."""
        if self._status == "closed":
            raise DeviceError(f"{self.name}: closed; create a new receiver to connect again")
        if self._thread is None:
            self._stop.clear()
            self._status = "connecting"
            self._thread = threading.Thread(target=self._run, name=f"{self.name}-recv", daemon=True)
            self._thread.start()
        return self

    def close(self, timeout_s: float = 2.0) -> None:
        """Stop the thread, close the socket, wake every waiter. Safe to call twice."""
        self._stop.set()
        sock = self._sock
        if sock is not None:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)
        self._thread = None
        self._status = "closed"
        self._any.close()
        with self._slots_lock:
            for slot in self._slots.values():
                slot.close()

    def __enter__(self) -> "IGTLReceiver":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- state
    @property
    def connected(self) -> bool:
        """True while a TCP connection is open (it may still be a half-open one, until timeout_s)."""
        return self._connected.is_set()

    @property
    def status(self) -> str:
        """'idle', 'connecting', 'connected', 'reconnecting' or 'closed'."""
        return self._status

    @property
    def devices(self) -> list[str]:
        with self._slots_lock:
            return list(self._slots)

    def wait_connected(self, timeout_s: float) -> bool:
        """Wait up to `timeout_s` for a connection; True if connected."""
        return self._connected.wait(timeout_s)

    def slot(self, device_name: str) -> LatestValue:
        """The device's latest-value slot (created empty if the device has not been seen)."""
        with self._slots_lock:
            slot = self._slots.get(device_name)
            if slot is None:
                slot = self._slots[device_name] = LatestValue(f"{self.name}:{device_name}")
                if self._stop.is_set() and self._thread is None and self._status == "closed":
                    slot.close()
            return slot

    def get(self, device_name: str):
        """(message, t_ns, seq) of the device's newest message, (None, 0, 0) if none; never waits."""
        return self.slot(device_name).get()

    def wait_message(self, device_name: str, seq: int = 0, timeout_s: float = 1.0):
        """Wait up to `timeout_s` for a message of the device newer than `seq`; (message, t_ns, seq) or None."""
        return self.slot(device_name).wait_newer(seq, timeout_s)

    # -- thread
    def _run(self) -> None:
        lo, hi = self.backoff_s
        backoff = lo
        while not self._stop.is_set():
            try:
                sock = self._connect()
                if sock is None:
                    self._stop.wait(backoff)
                    backoff = min(2 * backoff, hi)
                    continue
                self.n_connections += 1
                if self.n_connections > 1:
                    self.reconnects += 1
                self._sock = sock
                self._status = "connected"
                self._connected.set()
                logger.info("%s: connected to %s:%d", self.name, self.host, self.port)
                try:
                    reason, got_data = self._serve(sock)
                finally:
                    self._connected.clear()
                    self._sock = None
                    try:
                        sock.close()
                    except OSError:
                        pass
                if self._stop.is_set():
                    break
                backoff = lo if got_data else min(2 * backoff, hi)
                self.last_error = reason
                self._status = "reconnecting"
                self._warn.warning(
                    "lost", "%s: connection to %s:%d lost (%s); reconnecting", self.name, self.host, self.port, reason
                )
                self._stop.wait(backoff)
            except Exception as exc:  # never let the thread die: log and retry
                self.last_error = f"{type(exc).__name__}: {exc}"
                self._warn.warning("bug", "%s: receiver error %s; retrying", self.name, self.last_error)
                self._stop.wait(backoff)
                backoff = min(2 * backoff, hi)

    def _connect(self) -> socket.socket | None:
        try:
            sock = socket.create_connection((self.host, self.port), timeout=self.connect_timeout_s)
        except OSError as exc:
            self.last_error = f"connect failed: {exc}"
            # INFO, not WARNING: an absent peer is a state (status, last_error, the CLI's error line), not news
            logger.info("%s: cannot connect to %s:%d (%s); retrying", self.name, self.host, self.port, exc)
            return None
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE, 1)
        sock.settimeout(_POLL_S)
        return sock

    def _serve(self, sock: socket.socket) -> tuple[str, bool]:
        """Read until the connection dies; returns (reason, whether any message arrived)."""
        stream = _MessageStream(self.max_body_bytes, self.verify_crc)
        rxbuf = bytearray(_RECV_BYTES)
        rxview = memoryview(rxbuf)
        last_rx = time.monotonic()
        got_data = False
        batch: list = []
        batch_t0 = 0
        while not self._stop.is_set():
            try:
                n = sock.recv_into(rxbuf)
            except socket.timeout:
                if batch:
                    self._flush(batch)
                    batch = []
                if time.monotonic() - last_rx > self.timeout_s:
                    return f"no data for > {self.timeout_s:g} s (peer half-open or stalled)", got_data
                continue
            except OSError as exc:
                return f"socket error: {exc}", got_data
            if n == 0:
                return "peer closed the connection", got_data
            t_rx = now_ns()
            last_rx = time.monotonic()
            try:
                messages = stream.feed(rxview[:n])
            except DeviceError as exc:
                return str(exc), got_data
            if stream.n_bad + stream.n_unknown:
                self.n_bad_messages += stream.n_bad
                if stream.n_bad:
                    self._warn.warning("bad", "%s: dropped %d malformed/CRC-failed message(s)", self.name, stream.n_bad)
                if stream.n_unknown:
                    logger.debug("%s: skipped message types %s", self.name, sorted(stream.unknown_types))
                stream.n_bad = stream.n_unknown = 0
            for msg in messages:
                self.slot(msg.device_name).put(msg, t_rx)
                self._any.put(msg.device_name, t_rx)
                self.n_messages += 1
                if not batch:
                    batch_t0 = t_rx
                batch.append((msg, t_rx))
                got_data = True
            if batch and (not _readable(sock) or t_rx - batch_t0 > _COALESCE_NS):
                self._flush(batch)
                batch = []
        return "closed", got_data

    def _flush(self, batch: list) -> None:
        if self._on_batch is None:
            return
        try:
            self._on_batch(batch)
        except Exception as exc:  # a consumer bug must not kill the connection
            self._warn.warning("on_batch", "%s: on_batch failed: %s: %s", self.name, type(exc).__name__, exc)


def _readable(sock: socket.socket) -> bool:
    try:
        r, _, _ = select.select([sock], [], [], 0)
    except (OSError, ValueError):
        return False
    return bool(r)


class IGTLTrackerSource:
    """Tracker Source fed by OpenIGTLink TRANSFORM messages (PLUS Server or any OpenIGTLink server).

    Each burst of TRANSFORM messages that arrives together (PLUS sends every tool of a frame back to
    back) becomes one `TrackingSample`:
    `t_ns` = host receive time, `frame_number` = count of such frames since start,
    `device_time_s` = the newest message timestamp (sender's clock, s), tools = every known tool:
    its latest pose if received within `stale_s`, else MISSING. PLUS `TransformStatus` metadata sets the
    status (see `status_from_plus`).

    Iteration never blocks for long and never raises: if no frame arrives within `stale_s`, it yields
    an all-MISSING sample (`device_time_s` None, `frame_number` of the last real frame). If the consumer
    is slower than the stream, intermediate frames are skipped (`dropped` counts them). The iterator
    ends when the source is closed.

    Args:
        host, port: the server.
        tools: which devices to read. A mapping device name -> tool name; or a sequence of tool names
            (device names f"{tool}To{reference}"); or None: every device named "<Tool>To<reference>".
        reference: the tracker's frame name in PLUS device names ("Tracker" in "StylusToTracker").
        stale_s: a tool pose older than this is MISSING; also the iteration timeout, s.
        timeout_s: silence after which the connection is re-opened, s (PLUS streams continuously).
        backoff_s, connect_timeout_s, verify_crc: as `IGTLReceiver`.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        *,
        tools: Mapping[str, str] | Sequence[str] | None = None,
        reference: str = "Tracker",
        stale_s: float = 0.25,
        timeout_s: float = 2.0,
        connect_timeout_s: float = 1.0,
        backoff_s: tuple[float, float] = (0.05, 2.0),
        verify_crc: bool = True,
    ) -> None:
        self.reference = reference
        self.stale_s = _check_positive(stale_s, "stale_s")
        if tools is None:
            self._device_to_tool: dict[str, str] | None = None
        elif isinstance(tools, Mapping):
            self._device_to_tool = {_check_device_name(d, "tools"): str(t) for d, t in tools.items()}
        elif isinstance(tools, (str, bytes)):
            raise DeviceError(f"tools: expected a mapping or a sequence of tool names, got the string {tools!r}")
        else:
            self._device_to_tool = {_check_device_name(f"{t}To{reference}", "tools"): str(t) for t in tools}
        self._receiver = IGTLReceiver(
            host,
            port,
            timeout_s=timeout_s,
            connect_timeout_s=connect_timeout_s,
            backoff_s=backoff_s,
            verify_crc=verify_crc,
            on_batch=self._on_batch,
            name=f"igtl-tracker@{host}:{port}",
        )
        self._samples = LatestValue[TrackingSample]("tracking")
        self._tools: dict[str, LatestValue] = {}  # tool -> LatestValue[(ToolPose, device_time_s)]
        if self._device_to_tool is not None:
            for tool in self._device_to_tool.values():
                self._tools[tool] = LatestValue(tool)
        self._tools_lock = threading.Lock()
        self._frame = 0
        self._entered = False
        self.dropped = 0

    # -- Source protocol
    def __enter__(self) -> "IGTLTrackerSource":
        self._receiver.start()
        self._entered = True
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._samples.close()
        self._receiver.close()
        self._entered = False

    def __iter__(self) -> Iterator[TrackingSample]:
        if not self._entered:
            raise DeviceError("IGTLTrackerSource: enter it first (`with source: for sample in source: ...`)")
        _sample, t_last, seq = self._samples.get()
        if seq and now_ns() - t_last <= int(self.stale_s * 1e9):
            seq -= 1  # a fresh sample is waiting: hand it out first; a stale one is skipped
        first = True
        while True:
            got = self._samples.wait_newer(seq, self.stale_s)
            if got is None:
                if self._samples.closed:
                    return
                yield self._missing_sample()
                continue
            sample, _t, new_seq = got
            if not first:
                self.dropped += new_seq - seq - 1
            first = False
            seq = new_seq
            yield sample

    # -- state
    @property
    def connected(self) -> bool:
        return self._receiver.connected

    @property
    def reconnects(self) -> int:
        return self._receiver.reconnects

    @property
    def status(self) -> str:
        return self._receiver.status

    @property
    def last_error(self) -> str | None:
        return self._receiver.last_error

    @property
    def receiver(self) -> IGTLReceiver:
        return self._receiver

    @property
    def tools(self) -> list[str]:
        with self._tools_lock:
            return list(self._tools)

    def wait_connected(self, timeout_s: float) -> bool:
        return self._receiver.wait_connected(timeout_s)

    def latest_pose(self, tool: str) -> tuple[ToolPose, int, float | None]:
        """The tool's last received pose however old: (ToolPose, receive t_ns, device_time_s).

        (MISSING, 0, None) if the tool was never received. Survives disconnects.
        """
        with self._tools_lock:
            slot = self._tools.get(tool)
        if slot is None:
            return ToolPose.missing(), 0, None
        value, t_ns, seq = slot.get()
        if seq == 0:
            return ToolPose.missing(), 0, None
        return value[0], t_ns, value[1]

    # -- internals
    def _tool_name(self, device_name: str) -> str | None:
        if self._device_to_tool is not None:
            return self._device_to_tool.get(device_name)
        suffix = f"To{self.reference}"
        if device_name.endswith(suffix) and len(device_name) > len(suffix):
            return device_name[: -len(suffix)]
        return None

    def _on_batch(self, batch: list) -> None:
        t_last = 0
        device_time = None
        updated = False
        for msg, t_rx in batch:
            if msg.message_type != "TRANSFORM":
                continue
            tool = self._tool_name(msg.device_name)
            if tool is None:
                continue
            pose = _pose_from_transform_message(msg)
            with self._tools_lock:
                slot = self._tools.get(tool)
                if slot is None:
                    slot = self._tools[tool] = LatestValue(tool)
            slot.put((pose, float(msg.timestamp)), t_rx)
            updated = True
            t_last = max(t_last, t_rx)
            device_time = float(msg.timestamp) if device_time is None else max(device_time, float(msg.timestamp))
        if not updated:
            return
        self._frame += 1
        stale_ns = int(self.stale_s * 1e9)
        tools = {}
        with self._tools_lock:
            items = list(self._tools.items())
        for name, slot in items:
            value, t_pose, seq = slot.get()
            tools[name] = value[0] if seq and t_last - t_pose <= stale_ns else ToolPose.missing()
        self._samples.put(TrackingSample(t_last, self._frame, tools, device_time), t_last)

    def _missing_sample(self) -> TrackingSample:
        with self._tools_lock:
            names = list(self._tools)
        return TrackingSample(now_ns(), self._frame, {n: ToolPose.missing() for n in names}, None)


def _pose_from_transform_message(msg) -> ToolPose:
    matrix = np.asarray(msg.matrix, dtype=np.float64)
    status = status_from_plus(getattr(msg, "metadata", {}) or {})
    if matrix.shape != (4, 4) or not np.all(np.isfinite(matrix)):
        return ToolPose.missing()
    if status is ToolStatus.MISSING:
        return ToolPose.missing()  # PLUS sends an identity matrix with an invalid status
    return ToolPose(matrix, status)


# ----------------------------------------------------------------------------------------- senders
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


class IGTLSender:
    """Common send API of `IGTLServer` and `IGTLClientSender`: one latest-value slot per device.

    `send_*` validate and copy their input, build a pyigtl message, drop it into the device's slot and
    return at once; the connection threads pack it (once) and write it to every peer. A peer that is
    slower than the producer gets the newest message of each device, never a backlog (`dropped` counts
    the skipped ones). A peer connecting late first receives the latest message of every device.

    Args:
        send_timeout_s: a peer that does not accept data for this long is dropped, s.
        reference: frame name used by `write(TrackingSample)` ("<Tool>To<reference>").
    """

    def __init__(self, *, send_timeout_s: float = 2.0, reference: str = "Tracker", name: str = "igtl-send") -> None:
        self.send_timeout_s = _check_positive(send_timeout_s, "send_timeout_s")
        self.reference = reference
        self.name = name
        self._slots: dict[str, LatestValue[_Outgoing]] = {}
        self._slots_lock = threading.Lock()
        self._bell = LatestValue[str](f"{name}:bell")
        self._stop = threading.Event()
        self._warn = _RateLimitedLog(logger)
        self._stats_lock = threading.Lock()
        self.n_sent = 0
        self.bytes_sent = 0
        self.dropped = 0
        self._progress: dict[str, float] = {}  # peer -> monotonic time of its last completed send or receive

    # -- public send API
    def send_transform(self, device_name: str, transform, *, space: Space = "LPS", timestamp_s: float | None = None) -> None:
        """Queue a TRANSFORM (Slicer: a linear transform node named `device_name`).

        Args:
            device_name: <= 20 bytes, e.g. "ScopeToModel".
            transform: (4, 4) float, mm: parent_from_child, e.g. `model_from_scope`.
            space: the parent frame's convention: "LPS" (endoar model frame; left-multiplied by
                RAS_FROM_LPS) or "RAS" (sent as is: already RAS, or a tracker frame).
            timestamp_s: message timestamp, s since the epoch; default now.
        """
        _check_device_name(device_name)
        t = check_shape(transform, "4 4", name="transform")
        if _check_space(space) == "LPS":
            t = RAS_FROM_LPS @ t
        msg = pyigtl.TransformMessage(t, timestamp=_timestamp(timestamp_s), device_name=device_name)
        self._put(device_name, msg)

    def send_image(
        self,
        device_name: str,
        image,
        *,
        ijk_to_world=None,
        spacing_mm: Sequence[float] = (1.0, 1.0, 1.0),
        space: Space = "LPS",
        timestamp_s: float | None = None,
    ) -> None:
        """Queue an IMAGE of one slice (Slicer: a scalar or vector volume node named `device_name`).

        Args:
            device_name: <= 20 bytes, e.g. "Overlay", "Depth".
            image: (h, w, 3) or (h, w, 4) uint8 RGB(A); (h, w) uint8, uint16 or float32 (depth, mm;
                NaN is sent as is, Slicer shows it as the lowest value).
            ijk_to_world: (4, 4) voxel index (i = column, j = row, k = 0) -> world, mm, in `space`.
                Default diag(spacing_mm): with LPS, the picture shows upright in Slicer's axial view.
            spacing_mm: (3,) pixel spacing used when `ijk_to_world` is None.
            space: "LPS" (converted to RAS) or "RAS" (as is); the message is flagged RAS.
            timestamp_s: message timestamp, s since the epoch; default now.
        """
        _check_device_name(device_name)
        img = np.asarray(image)
        ok = (img.ndim == 3 and img.shape[2] in (3, 4) and img.dtype == np.uint8) or (
            img.ndim == 2 and img.dtype in (np.uint8, np.uint16, np.float32)
        )
        if not ok or min(img.shape[:2], default=0) < 1:
            raise ShapeError(
                f"image: expected (h, w, 3|4) uint8 or (h, w) uint8/uint16/float32, got {img.shape} {img.dtype}"
            )
        if max(img.shape[:2]) > 65535:
            raise ShapeError(f"image: OpenIGTLink sizes are uint16, got {img.shape}")
        if ijk_to_world is None:
            sp = check_shape(spacing_mm, "3", name="spacing_mm")
            ijk = np.diag([sp[0], sp[1], sp[2], 1.0])
        else:
            ijk = check_shape(ijk_to_world, "4 4", name="ijk_to_world")
        if _check_space(space) == "LPS":
            ijk = RAS_FROM_LPS @ ijk
        voxels = np.array(img[None], copy=True, order="C")  # pyigtl axes (k, j, i[, c]); copy: sent later
        msg = pyigtl.ImageMessage(
            voxels, ijk_to_world_matrix=ijk, world_coordinate_system="ras",
            timestamp=_timestamp(timestamp_s), device_name=device_name,
        )
        self._put(device_name, msg)

    def send_points(
        self,
        device_name: str,
        names: Sequence[str],
        points_mm,
        *,
        space: Space = "LPS",
        rgba: Sequence[int] = (255, 255, 0, 255),
        diameter_mm: float = 2.0,
        group: str = "Annotation",
        timestamp_s: float | None = None,
    ) -> None:
        """Queue a POINT list (Slicer: a markups point list node named `device_name`).

        Args:
            device_name: <= 20 bytes, e.g. "Annotations".
            names: N point labels, each <= 64 bytes.
            points_mm: (N, 3) float, mm, world frame in `space` (N may be 0: an empty list).
            space: "LPS" (x, y negated to RAS) or "RAS".
            rgba: colour, 4 ints 0..255.
            diameter_mm: glyph diameter, mm.
            group: group label, <= 32 bytes.
            timestamp_s: message timestamp, s since the epoch; default now.
        """
        _check_device_name(device_name)
        names = [str(n) for n in names]
        pts = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3) if len(names) == 0 else check_shape(
            points_mm, "N 3", name="points_mm"
        )
        if len(pts) != len(names):
            raise ShapeError(f"names: expected {len(pts)} names (one per point), got {len(names)}")
        for n in names:
            if len(n.encode("utf8")) > _POINT_NAME_BYTES:
                raise DeviceError(f"names: each name holds at most {_POINT_NAME_BYTES} bytes, got {n!r}")
        if len(group.encode("utf8")) > _POINT_GROUP_BYTES:
            raise DeviceError(f"group: at most {_POINT_GROUP_BYTES} bytes, got {group!r}")
        col = [int(c) for c in rgba]
        if len(col) != 4 or not all(0 <= c <= 255 for c in col):
            raise DeviceError(f"rgba: expected 4 ints in 0..255, got {tuple(rgba)}")
        if _check_space(space) == "LPS":
            pts = pts * np.array([-1.0, -1.0, 1.0])
        n = len(names)
        msg = _PointMessage(
            positions=pts.tolist(), names=names, rgba_colors=[col] * n, diameters=[float(diameter_mm)] * n,
            groups=[group] * n, owners=[""] * n, timestamp=_timestamp(timestamp_s), device_name=device_name,
        )
        self._put(device_name, msg)

    def write(self, record) -> None:
        """Sink interface: send a pipeline record.

        TrackingSample -> one TRANSFORM per OK tool, "<Tool>To<reference>", unchanged (tracker frame);
        non-OK tools are not sent (Slicer keeps their last pose). VideoFrame -> IMAGE "Video";
        DepthFrame -> IMAGE "Depth" (float32 mm).
        """
        if isinstance(record, TrackingSample):
            ts = record.device_time_s
            for tool, pose in record.tools.items():
                if pose.ok:
                    self.send_transform(f"{tool}To{self.reference}", pose.tracker_from_tool, space="RAS", timestamp_s=ts)
        elif isinstance(record, VideoFrame):
            self.send_image("Video", record.image, timestamp_s=record.device_time_s)
        elif isinstance(record, DepthFrame):
            self.send_image("Depth", np.asarray(record.depth_mm, dtype=np.float32))
        else:
            raise DeviceError(f"record: expected TrackingSample, VideoFrame or DepthFrame, got {type(record).__name__}")

    @property
    def devices(self) -> list[str]:
        with self._slots_lock:
            return list(self._slots)

    # -- internals
    def _put(self, device_name: str, message) -> None:
        with self._slots_lock:
            slot = self._slots.get(device_name)
            if slot is None:
                slot = self._slots[device_name] = LatestValue(device_name)
        slot.put(_Outgoing(message))
        self._bell.put(device_name)

    def _pump(self, sock: socket.socket, peer: str) -> str:
        """Send the newest message of each device to one peer until it fails or we stop; returns why."""
        sent: dict[str, int] = {}
        bell = 0
        sock.settimeout(self.send_timeout_s)
        self._progress[peer] = time.monotonic()
        while not self._stop.is_set():
            got = self._bell.wait_newer(bell, _POLL_S)
            if got is not None:
                bell = got[2]
            if _readable(sock):  # discard what the peer sends; b"" means it closed
                try:
                    if not sock.recv(65536):
                        return "peer closed the connection"
                except OSError as exc:
                    return f"socket error: {exc}"
                self._progress[peer] = time.monotonic()
            with self._slots_lock:
                slots = list(self._slots.items())
            for device, slot in slots:
                out, _t, seq = slot.get()
                last = sent.get(device, 0)
                if seq <= last:
                    continue
                try:
                    data = out.data()
                except Exception as exc:  # a message pyigtl cannot pack: skip it, keep the peer
                    self._warn.warning("pack", "%s: cannot pack %r: %s: %s", self.name, device, type(exc).__name__, exc)
                    sent[device] = seq
                    continue
                try:
                    sock.sendall(data)
                except socket.timeout:
                    return f"send timed out after {self.send_timeout_s:g} s (peer not reading)"
                except OSError as exc:
                    return f"send failed: {exc}"
                self._progress[peer] = time.monotonic()
                with self._stats_lock:
                    self.n_sent += 1
                    self.bytes_sent += len(data)
                    if last:
                        self.dropped += seq - last - 1
                sent[device] = seq
        return "closed"

    def _close_slots(self) -> None:
        self._bell.close()

    def _reopen(self) -> None:
        self._stop.clear()
        if self._bell.closed:  # restarted after close(): a fresh doorbell (slots keep their values)
            self._bell = LatestValue[str](f"{self.name}:bell")


def _timestamp(timestamp_s: float | None) -> float:
    return time.time() if timestamp_s is None else float(timestamp_s)


class IGTLServer(IGTLSender):
    """OpenIGTLink server that pushes to every connected client (3D Slicer in client mode, ...).

    Args:
        port: TCP port; 0 picks a free one (read `.port` after `start()`).
        host: interface to bind; "127.0.0.1" (default) accepts local clients only, "0.0.0.0" all.
        max_clients: connected clients at most; when full, a new connection evicts the client whose last completed
            send or receive is oldest if that was more than `evict_idle_s` ago, else it is refused (closed at once).
        evict_idle_s: see `max_clients`, s.
        send_buffer_bytes: the kernel send buffer per client (SO_SNDBUF): small, so that a client that does not read
            stalls (and is dropped after `send_timeout_s`) within seconds instead of after megabytes.
        send_timeout_s, reference: as `IGTLSender`.

    Clients may vanish at any time (closed, reset, half-open): a failed or stalled send drops that
    client only; idle or non-reading clients cannot lock the server out (`max_clients`). `start()` raises
    DeviceError if the port cannot be bound; nothing else raises.
    """

    def __init__(
        self,
        port: int = DEFAULT_PORT,
        host: str = "127.0.0.1",
        *,
        max_clients: int = 8,
        evict_idle_s: float = 5.0,
        send_buffer_bytes: int = 64 * 1024,
        send_timeout_s: float = 2.0,
        reference: str = "Tracker",
    ) -> None:
        if not (isinstance(port, int) and 0 <= port < 65536):
            raise DeviceError(f"port: expected an int in 0..65535, got {port!r}")
        self.evict_idle_s = _check_positive(evict_idle_s, "evict_idle_s")
        self.send_buffer_bytes = int(_check_positive(send_buffer_bytes, "send_buffer_bytes"))
        self.n_evicted = 0
        super().__init__(send_timeout_s=send_timeout_s, reference=reference, name=f"igtl-server:{port}")
        self.host = host
        self._requested_port = port
        self.max_clients = int(max_clients)
        self._lsock: socket.socket | None = None
        self._bound_port = 0
        self._accept_thread: threading.Thread | None = None
        self._clients: dict[int, tuple[socket.socket, threading.Thread, str]] = {}
        self._clients_lock = threading.Lock()
        self._next_id = 0
        self.n_accepted = 0
        self.n_disconnects = 0

    @property
    def port(self) -> int:
        """The bound port (the requested one before `start()`)."""
        return self._bound_port or self._requested_port

    @property
    def n_clients(self) -> int:
        with self._clients_lock:
            return len(self._clients)

    def wait_clients(self, n: int, timeout_s: float) -> bool:
        """Wait up to `timeout_s` until at least `n` clients are connected."""
        deadline = time.monotonic() + timeout_s
        while self.n_clients < n:
            if time.monotonic() > deadline:
                return False
            time.sleep(0.005)
        return True

    def start(self) -> "IGTLServer":
        if self._lsock is not None:
            return self
        lsock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        lsock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            lsock.bind((self.host, self._requested_port))
        except OSError as exc:
            lsock.close()
            raise DeviceError(f"port: cannot bind {self.host}:{self._requested_port} ({exc})") from exc
        lsock.listen(self.max_clients)
        lsock.settimeout(_POLL_S)
        self._lsock = lsock
        self._bound_port = lsock.getsockname()[1]
        self._reopen()
        self.name = f"igtl-server:{self.port}"
        self._accept_thread = threading.Thread(target=self._accept_loop, args=(lsock,), name=f"{self.name}-accept", daemon=True)
        self._accept_thread.start()
        logger.info("%s: listening on %s:%d", self.name, self.host, self.port)
        return self

    def close(self, timeout_s: float = 2.0) -> None:
        """Stop accepting, disconnect every client, join the threads. Safe to call twice."""
        self._stop.set()
        self._close_slots()
        lsock, self._lsock = self._lsock, None
        if lsock is not None:  # stop listening first: no client may complete a handshake into a dying server
            try:
                lsock.shutdown(socket.SHUT_RDWR)  # Linux: leaves LISTEN at once, even while accept() polls
            except OSError:
                pass
            lsock.close()
        if self._accept_thread is not None:
            self._accept_thread.join(timeout_s)
            self._accept_thread = None
        with self._clients_lock:
            clients = list(self._clients.values())
        for sock, _thread, _peer in clients:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        for _sock, thread, _peer in clients:
            thread.join(timeout_s)

    def __enter__(self) -> "IGTLServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def _accept_loop(self, lsock: socket.socket) -> None:
        while not self._stop.is_set():
            try:
                sock, addr = lsock.accept()
            except socket.timeout:
                continue
            except OSError as exc:
                if self._stop.is_set():
                    break
                self._warn.warning("accept", "%s: accept failed: %s", self.name, exc)
                self._stop.wait(_POLL_S)
                continue
            peer = f"{addr[0]}:{addr[1]}"
            if self.n_clients >= self.max_clients and not self._evict_idlest():
                self._warn.warning("full", "%s: refusing %s (max_clients=%d)", self.name, peer, self.max_clients)
                sock.close()
                continue
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.send_buffer_bytes)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE, 1)
            with self._clients_lock:
                cid = self._next_id
                self._next_id += 1
                thread = threading.Thread(target=self._client_loop, args=(cid, sock, peer), name=f"{self.name}-{peer}", daemon=True)
                self._clients[cid] = (sock, thread, peer)
                self.n_accepted += 1
            logger.info("%s: client %s connected", self.name, peer)
            thread.start()

    def _evict_idlest(self) -> bool:
        """Disconnect the client with the oldest progress if it is older than `evict_idle_s`; True if one was."""
        now = time.monotonic()
        with self._clients_lock:
            idle = [(self._progress.get(peer, 0.0), cid, sock, peer) for cid, (sock, _t, peer) in self._clients.items()]
        if not idle:
            return False
        last, cid, sock, peer = min(idle)
        if now - last < self.evict_idle_s:
            return False
        self._warn.warning("evict", "%s: evicting %s (no progress for %.1f s) for a new client", self.name, peer,
                           now - last)
        with self._clients_lock:
            self._clients.pop(cid, None)
        try:
            sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self.n_evicted += 1
        return True

    def _client_loop(self, cid: int, sock: socket.socket, peer: str) -> None:
        try:
            reason = self._pump(sock, peer)
        except Exception as exc:  # never let a client thread raise
            reason = f"{type(exc).__name__}: {exc}"
        finally:
            with self._clients_lock:
                self._clients.pop(cid, None)
            self._progress.pop(peer, None)
            try:
                sock.close()
            except OSError:
                pass
        if not self._stop.is_set():
            self.n_disconnects += 1
            if reason == "peer closed the connection":
                logger.info("%s: client %s disconnected", self.name, peer)
            else:
                self._warn.warning("client", "%s: client %s dropped (%s)", self.name, peer, reason)


class IGTLClientSender(IGTLSender):
    """Pushes to an OpenIGTLink server (3D Slicer with a connector in server mode), reconnecting.

    Args:
        host, port: the server (Slicer's default server port is 18944).
        backoff_s: (first, max) wait between connection attempts, s.
        connect_timeout_s: TCP connect timeout, s.
        send_timeout_s, reference: as `IGTLSender`.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        *,
        backoff_s: tuple[float, float] = (0.05, 2.0),
        connect_timeout_s: float = 1.0,
        send_timeout_s: float = 2.0,
        reference: str = "Tracker",
    ) -> None:
        if not (isinstance(port, int) and 0 < port < 65536):
            raise DeviceError(f"port: expected an int in 1..65535, got {port!r}")
        super().__init__(send_timeout_s=send_timeout_s, reference=reference, name=f"igtl-client-send@{host}:{port}")
        self.host = host
        self.port = port
        self.backoff_s = _check_backoff(backoff_s)
        self.connect_timeout_s = _check_positive(connect_timeout_s, "connect_timeout_s")
        self._thread: threading.Thread | None = None
        self._sock: socket.socket | None = None
        self._connected = threading.Event()
        self.reconnects = 0
        self.n_connections = 0
        self.last_error: str | None = None

    @property
    def connected(self) -> bool:
        return self._connected.is_set()

    def wait_connected(self, timeout_s: float) -> bool:
        return self._connected.wait(timeout_s)

    def start(self) -> "IGTLClientSender":
        if self._thread is None:
            self._reopen()
            self._thread = threading.Thread(target=self._run, name=f"{self.name}", daemon=True)
            self._thread.start()
        return self

    def close(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        self._close_slots()
        sock = self._sock
        if sock is not None:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    def __enter__(self) -> "IGTLClientSender":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def _run(self) -> None:
        lo, hi = self.backoff_s
        backoff = lo
        while not self._stop.is_set():
            try:
                sock = socket.create_connection((self.host, self.port), timeout=self.connect_timeout_s)
            except OSError as exc:
                self.last_error = f"connect failed: {exc}"
                logger.info("%s: cannot connect (%s); retrying", self.name, exc)  # a state (last_error), see above
                self._stop.wait(backoff)
                backoff = min(2 * backoff, hi)
                continue
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.n_connections += 1
            if self.n_connections > 1:
                self.reconnects += 1
            self._sock = sock
            self._connected.set()
            try:
                reason = self._pump(sock, f"{self.host}:{self.port}")
            except Exception as exc:
                reason = f"{type(exc).__name__}: {exc}"
            finally:
                self._connected.clear()
                self._sock = None
                sock.close()
            if self._stop.is_set():
                break
            self.last_error = reason
            self._warn.warning("lost", "%s: connection lost (%s); reconnecting", self.name, reason)
            backoff = lo
            self._stop.wait(backoff)
