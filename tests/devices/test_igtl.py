"""OpenIGTLink adapters on loopback (127.0.0.1, ephemeral ports, bounded waits).

Peers: pyigtl's own OpenIGTLinkClient / OpenIGTLinkServer read and write the same bytes as PLUS and
Slicer; raw sockets play a half-open server, a vanishing client and a stalled client.
"""

from __future__ import annotations

import signal
import socket
import struct
import threading
import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

pyigtl = pytest.importorskip("pyigtl")

from endoar.devices.igtl import (  # noqa: E402
    RAS_FROM_LPS,
    IGTLClientSender,
    IGTLReceiver,
    IGTLServer,
    IGTLTrackerSource,
    image_from_message,
    points_from_message,
    status_from_plus,
)
from endoar.devices.source import Source  # noqa: E402
from endoar.errors import DeviceError, ShapeError  # noqa: E402
from endoar.geometry.transforms import make_transform  # noqa: E402
from endoar.streams.records import ToolStatus, TrackingSample, VideoFrame  # noqa: E402

pytestmark = pytest.mark.timeout(30)


# ------------------------------------------------------------------------------------ helpers
@pytest.fixture
def server():
    srv = IGTLServer(0).start()
    yield srv
    srv.close()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _random_transform(rng, scale=400.0):
    return make_transform(Rotation.random(random_state=rng).as_matrix(), rng.uniform(-scale, scale, 3))


def _first(source, pred, timeout_s=3.0):
    """First sample from `source` satisfying `pred`, iterating at most `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    for sample in source:
        if pred(sample):
            return sample
        if time.monotonic() > deadline:
            raise AssertionError(f"no matching sample within {timeout_s} s (status={source.status})")
    raise AssertionError("source ended")


class _RawServer:
    """Listening socket on 127.0.0.1 that hands each accepted connection to `handler(conn)` in a thread."""

    def __init__(self, handler, port=0):
        self.lsock = socket.socket()
        self.lsock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.lsock.bind(("127.0.0.1", port))
        self.lsock.listen(8)
        self.lsock.settimeout(0.05)
        self.port = self.lsock.getsockname()[1]
        self.handler = handler
        self.accepted = 0
        self.conns = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._loop, daemon=True)
        self.thread.start()

    def _loop(self):
        while not self.stop.is_set():
            try:
                conn, _ = self.lsock.accept()
            except socket.timeout:
                continue
            except OSError:
                return
            self.accepted += 1
            self.conns.append(conn)
            threading.Thread(target=self.handler, args=(conn,), daemon=True).start()

    def close(self):
        self.stop.set()
        self.thread.join(1)
        self.lsock.close()
        for c in self.conns:
            try:
                c.close()
            except OSError:
                pass


# ------------------------------------------------------------------------------------ TRANSFORM
def test_smoke_tracker_source_is_a_source():
    src = IGTLTrackerSource("127.0.0.1", _free_port(), tools=["Stylus"])
    assert isinstance(src, Source)
    with pytest.raises(DeviceError, match="enter"):
        next(iter(src))


def test_feature_transform_round_trip_exact_to_float32(server, rng):
    transforms = [_random_transform(rng) for _ in range(20)]
    with IGTLTrackerSource("127.0.0.1", server.port, tools=["Stylus"], stale_s=0.5) as src:
        assert src.wait_connected(2.0) and server.wait_clients(1, 2.0)
        frame = 0
        for i, t in enumerate(transforms):
            stamp = 1.7e9 + i * 0.025
            t_send = time.monotonic_ns()
            server.send_transform("StylusToTracker", t, space="RAS", timestamp_s=stamp)
            s = _first(src, lambda s: s.frame_number > frame and s.pose("Stylus").ok)
            frame = s.frame_number
            got = s.pose("Stylus").tracker_from_tool
            # float32 on the wire: exactly the float32-rounded matrix ...
            np.testing.assert_array_equal(got, t.astype(np.float32).astype(np.float64))
            # ... i.e. rotation within 1e-6 and translation within float32's relative precision
            np.testing.assert_allclose(got[:3, :3], t[:3, :3], atol=1e-6, rtol=0)
            np.testing.assert_allclose(got[:3, 3], t[:3, 3], rtol=1.2e-7, atol=0)
            assert abs(s.device_time_s - stamp) < 1e-6
            assert t_send <= s.t_ns <= time.monotonic_ns()
        assert frame == len(transforms)  # one frame per message here (sent one at a time)
        assert src.reconnects == 0


def test_feature_transform_lps_converted_to_ras(server, rng):
    model_from_scope = _random_transform(rng, 100.0)
    with IGTLTrackerSource("127.0.0.1", server.port, tools={"ScopeToModel": "Scope"}) as src:
        server.send_transform("ScopeToModel", model_from_scope)  # default space="LPS"
        s = _first(src, lambda s: s.pose("Scope").ok)
    expected = np.diag([-1.0, -1.0, 1.0, 1.0]) @ model_from_scope
    np.testing.assert_allclose(s.pose("Scope").tracker_from_tool, expected, atol=1e-4)
    np.testing.assert_array_equal(RAS_FROM_LPS @ RAS_FROM_LPS, np.eye(4))  # its own inverse


def test_feature_all_tools_of_a_frame_and_name_mapping(server, rng):
    a, b = _random_transform(rng), _random_transform(rng)
    with IGTLTrackerSource("127.0.0.1", server.port, stale_s=1.0) as src:  # tools=None: "*ToTracker"
        assert server.wait_clients(1, 2.0)
        server.send_transform("StylusToTracker", a, space="RAS")
        server.send_transform("ReferenceToTracker", b, space="RAS")
        server.send_transform("StylusToReference", b, space="RAS")  # other frame: ignored
        s = _first(src, lambda s: s.pose("Stylus").ok and s.pose("Reference").ok)
        assert set(s.tools) == {"Stylus", "Reference"}
        np.testing.assert_allclose(s.pose("Reference").tracker_from_tool, b, atol=1e-4)
        assert sorted(src.tools) == ["Reference", "Stylus"]


def test_feature_stale_tool_becomes_missing_but_latest_is_kept(server, rng):
    a = _random_transform(rng)
    with IGTLTrackerSource("127.0.0.1", server.port, tools=["Stylus", "Reference"], stale_s=0.1) as src:
        assert server.wait_clients(1, 2.0)
        server.send_transform("StylusToTracker", a, space="RAS")
        s = _first(src, lambda s: s.pose("Stylus").ok)
        assert s.pose("Reference").status is ToolStatus.MISSING  # never received
        # nothing new: within stale_s (+ slack) the iterator yields an all-MISSING sample
        t0 = time.monotonic()
        it = iter(src)
        s2 = next(it)
        while s2.pose("Stylus").ok:
            s2 = next(it)
        assert time.monotonic() - t0 < 1.0
        s3 = next(iter(src))  # a new iterator does not start with the old (stale) sample
        assert not s3.pose("Stylus").ok
        assert s2.device_time_s is None and set(s2.tools) == {"Stylus", "Reference"}
        pose, t_ns, _dev = src.latest_pose("Stylus")  # the last real pose is still there
        assert pose.ok and t_ns == s.t_ns
        np.testing.assert_allclose(pose.tracker_from_tool, a, atol=1e-4)


def test_feature_plus_transform_status_metadata(rng):
    """PLUS (OpenIGTLink v3 header) marks invalid tools with TransformStatus metadata."""
    t = _random_transform(rng)

    def handler(conn):
        for dev, status in (("StylusToTracker", "OK"), ("ProbeToTracker", "OUT_OF_VIEW"), ("NeedleToTracker", "INVALID")):
            msg = pyigtl.TransformMessage(t if status == "OK" else np.eye(4), device_name=dev)
            msg.header_version = 2
            msg.metadata = {"TransformStatus": status}
            conn.sendall(msg.pack())
        time.sleep(5)

    raw = _RawServer(handler)
    try:
        with IGTLTrackerSource("127.0.0.1", raw.port, stale_s=1.0) as src:
            s = _first(src, lambda s: len(s.tools) == 3)
    finally:
        raw.close()
    assert s.pose("Stylus").status is ToolStatus.OK
    np.testing.assert_allclose(s.pose("Stylus").tracker_from_tool, t, atol=1e-4)
    assert s.pose("Probe").status is ToolStatus.OUT_OF_VOLUME
    assert s.pose("Needle").status is ToolStatus.MISSING
    assert np.all(np.isnan(s.pose("Needle").tracker_from_tool))
    assert status_from_plus({"TransformValid": "false"}) is ToolStatus.MISSING
    assert status_from_plus({}) is ToolStatus.OK


def test_feature_pyigtl_server_as_plus_stand_in(rng):
    """pyigtl's own server (what many PLUS-like tools use) feeds the tracker source."""
    t = _random_transform(rng)
    port = _free_port()
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    srv = pyigtl.OpenIGTLinkServer(port=port, local_server=True)
    try:
        with IGTLTrackerSource("127.0.0.1", port, tools=["Stylus"]) as src:
            deadline = time.monotonic() + 5
            while not srv.is_connected() and time.monotonic() < deadline:
                time.sleep(0.01)
            srv.send_message(pyigtl.TransformMessage(t, device_name="StylusToTracker"), wait=True)
            s = _first(src, lambda s: s.pose("Stylus").ok)
        np.testing.assert_array_equal(s.pose("Stylus").tracker_from_tool, t.astype(np.float32).astype(np.float64))
    finally:
        srv.stop()
        for sig, h in handlers.items():
            signal.signal(sig, h)


# ------------------------------------------------------------------------------------ IMAGE, POINT
def test_feature_image_round_trip_rgb_and_depth(server, rng):
    rgb = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)  # non-square: catches a transposition
    depth = rng.uniform(5.0, 80.0, (48, 64)).astype(np.float32)
    depth[3, 5] = np.nan
    depth16 = rng.integers(0, 65535, (30, 20), dtype=np.uint16)
    with IGTLReceiver("127.0.0.1", server.port) as rx:
        assert rx.wait_connected(2.0) and server.wait_clients(1, 2.0)
        server.send_image("Overlay", rgb, spacing_mm=(0.5, 0.5, 1.0))
        server.send_image("Depth", depth)
        server.send_image("Depth16", depth16, space="RAS")
        got = {d: rx.wait_message(d, 0, 3.0) for d in ("Overlay", "Depth", "Depth16")}
    for d, g in got.items():
        assert g is not None, d
    img, ijk = image_from_message(got["Overlay"][0])
    assert img.shape == (48, 64, 3) and img.dtype == np.uint8
    np.testing.assert_array_equal(img, rgb)
    np.testing.assert_allclose(ijk, RAS_FROM_LPS @ np.diag([0.5, 0.5, 1.0, 1.0]), atol=1e-6)
    assert got["Overlay"][0].world_coordinate_system == "ras"
    dimg, _ = image_from_message(got["Depth"][0])
    assert dimg.dtype == np.float32 and dimg.shape == (48, 64)
    np.testing.assert_array_equal(dimg, depth)  # NaN == NaN in assert_array_equal
    d16, ijk16 = image_from_message(got["Depth16"][0])
    np.testing.assert_array_equal(d16, depth16)
    np.testing.assert_allclose(ijk16, np.eye(4), atol=1e-6)


def test_feature_image_read_by_pyigtl_client(server, rng):
    """The same bytes decode with pyigtl's own client (the reader Slicer-side tools use)."""
    rgb = rng.integers(0, 256, (16, 24, 3), dtype=np.uint8)
    client = pyigtl.OpenIGTLinkClient("127.0.0.1", server.port)
    try:
        assert server.wait_clients(1, 3.0)
        server.send_image("Overlay", rgb)
        msg = client.wait_for_message("Overlay", timeout=3)
    finally:
        client.stop()
    assert msg is not None
    np.testing.assert_array_equal(msg.image[0], rgb)


def test_feature_points_round_trip(server):
    names = ["tumour", "carotid-L", "optic nerve"]
    pts_lps = np.array([[10.5, -20.25, 30.0], [-4.0, 5.5, -66.125], [100.0, 200.0, 300.0]])
    with IGTLReceiver("127.0.0.1", server.port) as rx:
        assert server.wait_clients(1, 2.0)
        server.send_points("Annotations", names, pts_lps, rgba=(255, 0, 0, 255), diameter_mm=3.0)
        got = rx.wait_message("Annotations", 0, 3.0)
        assert got is not None
        got_names, pts = points_from_message(got[0])
        assert got_names == names
        np.testing.assert_allclose(pts, pts_lps * [-1, -1, 1], rtol=1e-7, atol=1e-6)  # RAS on the wire
        assert got[0].rgba_colors[0] == (255, 0, 0, 255)
        assert got[0].diameters[0] == pytest.approx(3.0)
        assert got[0].groups[0] == "Annotation"
        server.send_points("Annotations", [], np.zeros((0, 3)))  # all annotations deleted
        empty = rx.wait_message("Annotations", got[2], 3.0)
        assert empty is not None
        assert points_from_message(empty[0])[0] == []


def test_feature_write_records_as_sink(server, rng):
    t = _random_transform(rng)
    frame = rng.integers(0, 256, (8, 12, 3), dtype=np.uint8)
    from endoar.streams.records import ToolPose

    sample = TrackingSample(1, 1, {"Scope": ToolPose(t), "Pointer": ToolPose.missing()}, 1.7e9)
    with IGTLReceiver("127.0.0.1", server.port) as rx:
        assert server.wait_clients(1, 2.0)
        server.write(sample)
        server.write(VideoFrame(2, 2, frame))
        g = rx.wait_message("ScopeToTracker", 0, 3.0)
        v = rx.wait_message("Video", 0, 3.0)
    assert g is not None and v is not None
    np.testing.assert_allclose(g[0].matrix, t, atol=1e-4)  # tracker frame: sent unchanged
    assert "PointerToTracker" not in rx.devices  # MISSING tools are not sent
    np.testing.assert_array_equal(image_from_message(v[0])[0], frame)


# ------------------------------------------------------------------------------------ robustness
def test_feature_client_vanishing_mid_stream_does_not_crash_server(server, rng):
    img = rng.integers(0, 256, (256, 256, 3), dtype=np.uint8)
    with IGTLReceiver("127.0.0.1", server.port) as healthy:
        # a client that reads a little, then resets the connection (RST) mid-message
        rogue = socket.create_connection(("127.0.0.1", server.port))
        assert server.wait_clients(2, 2.0)
        stop = threading.Event()

        def produce():
            i = 0
            while not stop.is_set():
                server.send_image("Overlay", img)
                server.send_transform("ScopeToModel", _random_transform(rng), timestamp_s=1.7e9 + i)
                i += 1
                time.sleep(0.002)

        prod = threading.Thread(target=produce, daemon=True)
        prod.start()
        try:
            rogue.recv(1000)
            rogue.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            rogue.close()
            deadline = time.monotonic() + 5
            while server.n_disconnects < 1 and time.monotonic() < deadline:
                time.sleep(0.01)
            assert server.n_disconnects == 1 and server.n_clients == 1
            seq = healthy.get("ScopeToModel")[2]
            assert healthy.wait_message("ScopeToModel", seq, 2.0) is not None  # still streaming
            # a new client can join and gets data at once
            with IGTLReceiver("127.0.0.1", server.port) as late:
                assert late.wait_message("Overlay", 0, 3.0) is not None
        finally:
            stop.set()
            prod.join(2)
    assert healthy.reconnects == 0


def test_feature_stalled_client_is_dropped_and_others_keep_real_time(rng):
    img = rng.integers(0, 256, (256, 256, 3), dtype=np.uint8)
    with IGTLServer(0, send_timeout_s=0.3) as server, IGTLReceiver("127.0.0.1", server.port) as healthy:
        stalled = socket.socket()
        stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        stalled.connect(("127.0.0.1", server.port))  # connects, never reads (a frozen viewer)
        try:
            assert server.wait_clients(2, 2.0)
            deadline = time.monotonic() + 10
            while server.n_disconnects < 1 and time.monotonic() < deadline:
                server.send_image("Overlay", img)
                time.sleep(0.005)
            assert server.n_disconnects == 1
            seq = healthy.get("Overlay")[2]
            server.send_image("Overlay", img)
            assert healthy.wait_message("Overlay", seq, 2.0) is not None
        finally:
            stalled.close()


def test_feature_slow_client_gets_latest_frames_not_a_backlog(rng):
    """A client reading at ~3 MB/s while 256x256 RGB frames are produced at up to 1 kHz: the server
    skips the frames it could not deliver (drop-old), so what arrives last is the newest frame."""
    imgs = [np.full((256, 256, 3), i, dtype=np.uint8) for i in range(256)]
    with IGTLServer(0) as server:
        slow = socket.socket()
        slow.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 16384)
        slow.connect(("127.0.0.1", server.port))
        slow.settimeout(1.0)
        try:
            assert server.wait_clients(1, 2.0)
            n_produced = 0
            t_end = time.monotonic() + 1.0
            while time.monotonic() < t_end:
                server.send_image("Overlay", imgs[n_produced % 256])
                n_produced += 1
                try:
                    slow.recv(16384)
                except socket.timeout:
                    pass
                time.sleep(0.001)
        finally:
            slow.close()
    assert server.dropped > 0
    assert server.n_sent + server.dropped <= n_produced
    assert server.n_sent < n_produced / 2


def test_feature_tracker_source_survives_server_restart(rng):
    a, b = _random_transform(rng), _random_transform(rng)
    srv = IGTLServer(0).start()
    port = srv.port
    with IGTLTrackerSource("127.0.0.1", port, tools=["Stylus"], stale_s=0.05, backoff_s=(0.02, 0.1)) as src:
        srv.send_transform("StylusToTracker", a, space="RAS")
        s1 = _first(src, lambda s: s.pose("Stylus").ok)
        srv.close()  # the server goes away
        s_missing = _first(src, lambda s: not s.pose("Stylus").ok, timeout_s=2.0)
        assert s_missing.frame_number == s1.frame_number
        deadline = time.monotonic() + 3
        while src.connected and time.monotonic() < deadline:
            time.sleep(0.01)
        assert not src.connected
        assert src.latest_pose("Stylus")[0].ok  # the latest sample is not lost
        srv2 = IGTLServer(port).start()  # ... and comes back on the same port
        try:
            assert src.wait_connected(3.0)
            srv2.send_transform("StylusToTracker", b, space="RAS")
            s2 = _first(src, lambda s: s.pose("Stylus").ok and s.frame_number > s1.frame_number)
            assert src.reconnects == 1
        finally:
            srv2.close()
        np.testing.assert_allclose(s2.pose("Stylus").tracker_from_tool, b, atol=1e-4)


def test_feature_half_open_server_gives_missing_samples_not_a_hang():
    def silent(conn):  # accepts, never sends, never closes
        time.sleep(10)

    raw = _RawServer(silent)
    try:
        with IGTLTrackerSource("127.0.0.1", raw.port, tools=["Stylus"], stale_s=0.05, timeout_s=0.3, backoff_s=(0.02, 0.05)) as src:
            assert src.wait_connected(2.0)
            t0 = time.monotonic()
            it = iter(src)
            samples = [next(it) for _ in range(5)]
            assert time.monotonic() - t0 < 1.0  # ~5 x stale_s, never blocked
            assert all(not s.pose("Stylus").ok for s in samples)
            deadline = time.monotonic() + 3
            while raw.accepted < 2 and time.monotonic() < deadline:
                next(it)
            assert raw.accepted >= 2  # the silent connection was detected and re-opened
            assert src.reconnects >= 1
            assert "no data" in (src.last_error or "")
    finally:
        raw.close()


def test_feature_no_server_yet_then_connects(rng):
    port = _free_port()
    with IGTLTrackerSource("127.0.0.1", port, tools=["Stylus"], stale_s=0.05, backoff_s=(0.02, 0.05)) as src:
        it = iter(src)
        assert not next(it).pose("Stylus").ok  # nobody there: MISSING, no exception
        assert src.status in ("connecting", "reconnecting") and not src.connected
        with IGTLServer(port) as srv:
            assert src.wait_connected(3.0)
            srv.send_transform("StylusToTracker", _random_transform(rng), space="RAS")
            assert _first(src, lambda s: s.pose("Stylus").ok).pose("Stylus").ok
        assert src.reconnects == 0  # first successful connection is not a reconnect


def test_feature_garbage_and_bad_crc_do_not_kill_the_receiver(rng):
    t = _random_transform(rng)
    good = pyigtl.TransformMessage(t, device_name="StylusToTracker").pack()
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF  # body byte flipped: CRC mismatch
    calls = []

    def handler(conn):
        calls.append(1)
        if len(calls) == 1:
            conn.sendall(bytes(bad_crc) + good)
            time.sleep(0.1)
            conn.sendall(b"\xff" * 100)  # garbage header: stream out of sync -> reconnect
        else:
            conn.sendall(good)
        time.sleep(5)

    raw = _RawServer(handler)
    try:
        with IGTLTrackerSource("127.0.0.1", raw.port, tools=["Stylus"], backoff_s=(0.02, 0.05)) as src:
            s = _first(src, lambda s: s.pose("Stylus").ok)
            np.testing.assert_allclose(s.pose("Stylus").tracker_from_tool, t, atol=1e-4)
            deadline = time.monotonic() + 3
            while src.reconnects < 1 and time.monotonic() < deadline:
                time.sleep(0.01)
            assert src.reconnects == 1
            assert src.receiver.n_bad_messages == 1
            assert "header version" in src.last_error
    finally:
        raw.close()


def test_feature_client_sender_to_a_slicer_like_server(rng):
    """IGTLClientSender connects to a server (Slicer connector in server mode) and reconnects."""
    t = _random_transform(rng)
    received = []

    def handler(conn):
        conn.settimeout(3)
        buf = b""
        while len(buf) < 58 + 48:
            chunk = conn.recv(4096)
            if not chunk:
                break
            buf += chunk
        received.append(buf)
        conn.close()  # Slicer closes the connector

    raw = _RawServer(handler)
    try:
        with IGTLClientSender("127.0.0.1", raw.port, backoff_s=(0.02, 0.05)) as tx:
            tx.send_transform("ScopeToModel", t, space="RAS")
            deadline = time.monotonic() + 3
            while (len(received) < 2 or tx.reconnects < 1) and time.monotonic() < deadline:
                time.sleep(0.01)
        assert len(received) >= 2 and tx.reconnects >= 1  # reconnected, re-sent the latest pose
        fields = pyigtl.MessageBase.parse_header(received[1][:58])
        msg = pyigtl.TransformMessage()
        msg.unpack(fields, received[1][58 : 58 + fields["body_size"]])
        np.testing.assert_allclose(msg.matrix, t, atol=1e-4)
    finally:
        raw.close()


# ------------------------------------------------------------------------------------ bad input
@pytest.mark.parametrize(
    "call, exc",
    [
        (lambda s: s.send_transform("X" * 21, np.eye(4)), DeviceError),
        (lambda s: s.send_transform("T", np.eye(3)), ShapeError),
        (lambda s: s.send_transform("T", np.full((4, 4), np.nan)), ShapeError),
        (lambda s: s.send_transform("T", np.eye(4), space="lps"), DeviceError),
        (lambda s: s.send_image("I", np.zeros((4, 4, 3), np.float32)), ShapeError),
        (lambda s: s.send_image("I", np.zeros((4, 4), np.float64)), ShapeError),
        (lambda s: s.send_image("I", np.zeros((4, 4, 2), np.uint8)), ShapeError),
        (lambda s: s.send_points("P", ["a"], np.zeros((2, 3))), ShapeError),
        (lambda s: s.send_points("P", ["a" * 65], np.zeros((1, 3))), DeviceError),
        (lambda s: s.write("not a record"), DeviceError),
    ],
)
def test_exception_bad_send_input(call, exc):
    srv = IGTLServer(0)  # not started: validation happens before anything is queued
    with pytest.raises(exc):
        call(srv)
    assert srv.devices == []


def test_exception_closed_source_cannot_restart():
    src = IGTLTrackerSource("127.0.0.1", _free_port(), tools=["Stylus"])
    with src:
        pass
    with pytest.raises(DeviceError, match="closed"):
        src.__enter__()


def test_exception_bad_constructor_args():
    with pytest.raises(DeviceError, match="port"):
        IGTLTrackerSource("127.0.0.1", 70000)
    with pytest.raises(DeviceError, match="stale_s"):
        IGTLTrackerSource("127.0.0.1", 18944, stale_s=0)
    with pytest.raises(DeviceError, match="tools"):
        IGTLTrackerSource("127.0.0.1", 18944, tools="Stylus")
    with pytest.raises(DeviceError, match="backoff_s"):
        IGTLReceiver(backoff_s=(1.0, 0.5))
    srv = IGTLServer(0).start()
    try:
        with pytest.raises(DeviceError, match="bind"):
            IGTLServer(srv.port).start()
    finally:
        srv.close()


def test_exception_non_rigid_transform_is_invalid_not_ok(rng):
    """Issue 11 class 2: a TRANSFORM of diag(3, 3, 3, 1) (or any scaled / sheared matrix) arrives as INVALID."""
    good = _random_transform(rng)

    def handler(conn):
        for dev, m in (("ScaledToTracker", np.diag([3.0, 3.0, 3.0, 1.0])), ("GoodToTracker", good)):
            conn.sendall(pyigtl.TransformMessage(m, device_name=dev).pack())
        time.sleep(5)

    raw = _RawServer(handler)
    try:
        with IGTLTrackerSource("127.0.0.1", raw.port, stale_s=1.0) as src:
            s = _first(src, lambda s: len(s.tools) == 2)
    finally:
        raw.close()
    assert s.pose("Scaled").status is ToolStatus.INVALID and not s.pose("Scaled").ok
    assert s.pose("Good").ok


def test_exception_idle_clients_cannot_lock_the_server_out():
    """Issue 11 class 7: clients that connect and never read used to fill max_clients for minutes."""
    with IGTLServer(0, max_clients=2, evict_idle_s=0.3) as srv:
        idle = [socket.create_connection(("127.0.0.1", srv.port)) for _ in range(2)]
        assert srv.wait_clients(2, 2.0)
        time.sleep(0.5)  # both idle longer than evict_idle_s
        legit = socket.create_connection(("127.0.0.1", srv.port))
        deadline = time.monotonic() + 3.0
        while srv.n_evicted < 1 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert srv.n_evicted == 1 and srv.n_clients == 2
        srv.send_transform("ScopeToTracker", np.eye(4), space="RAS")
        legit.settimeout(3.0)
        assert len(legit.recv(4096)) >= 58  # an OpenIGTLink header at least: the newcomer is served
        for s in (*idle, legit):
            s.close()
