"""Receiving OpenIGTLink: `IGTLReceiver` (one reconnecting connection into latest-value slots) and
`IGTLTrackerSource` (a tracker Source of TRANSFORM messages, e.g. from PLUS Server)."""

from __future__ import annotations

import logging
import socket
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence

from endoar.devices.igtl.messages import (DEFAULT_PORT, _COALESCE_NS, _DEFAULT_MAX_BODY, _MessageStream, _POLL_S,
                                          _RECV_BYTES, _RateLimitedLog, _check_backoff, _check_device_name,
                                          _check_positive, _pose_from_transform_message, _readable)
from endoar.errors import DeviceError
from endoar.streams.latest import LatestValue
from endoar.streams.records import ToolPose, TrackingSample, now_ns

logger = logging.getLogger(__name__)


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


