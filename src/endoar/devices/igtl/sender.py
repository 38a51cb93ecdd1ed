"""Sending OpenIGTLink: `IGTLSender` (latest-value slots per device), `IGTLServer` (pushes to every client, e.g.
3D Slicer in client mode; evicts idle clients when full) and `IGTLClientSender` (pushes to a server)."""

from __future__ import annotations

import logging
import socket
import threading
import time
from collections.abc import Sequence

import numpy as np

try:
    import pyigtl
except ImportError as exc:  # pragma: no cover - depends on the environment
    raise ImportError("endoar.devices.igtl needs pyigtl: pip install pyigtl (extra endoar[igtl])") from exc

from endoar.checks import check_shape
from endoar.devices.igtl.messages import (DEFAULT_PORT, RAS_FROM_LPS, Space, _Outgoing, _POINT_GROUP_BYTES,
                                          _POINT_NAME_BYTES, _POLL_S, _PointMessage, _RateLimitedLog, _check_backoff,
                                          _check_device_name, _check_positive, _check_space, _readable, _timestamp)
from endoar.errors import DeviceError, ShapeError
from endoar.streams.latest import LatestValue
from endoar.streams.records import DepthFrame, TrackingSample, VideoFrame

logger = logging.getLogger(__name__)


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
