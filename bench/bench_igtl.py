"""Benchmark: OpenIGTLink send -> receive latency on loopback, against peers measured in the same run.

    python bench/bench_igtl.py --out out/bench [--quick]

Writes DIR/igtl.json and prints a table. For each payload (TRANSFORM 4x4; IMAGE 256x256 RGB uint8):
- endoar: `IGTLServer.send_*` -> background pack (pyigtl, CRC64) + send -> `IGTLReceiver` thread: the
  time its last byte was read (the t_ns a sample carries) and the time the decoded message reaches
  the consumer (IMAGE: `wait_message`; TRANSFORM: the `IGTLTrackerSource` iterator yields the
  TrackingSample, what the pipeline sees). IMAGE also without the receiver's CRC64 check.
- raw socket: the same number of bytes through one loopback TCP connection (TCP_NODELAY), sender in
  the calling thread, receiver thread reading exactly that many bytes: the floor any OpenIGTLink
  stack in Python pays.
- pyigtl: its own `OpenIGTLinkServer.send_message` -> `OpenIGTLinkClient.wait_for_message` (both poll
  at 10 ms), fewer messages.
Messages are sent one at a time (the next only after the previous arrived): latency, not throughput.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import signal
import socket
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pyigtl

from endoar.devices.igtl import IGTLReceiver, IGTLServer, IGTLTrackerSource
from endoar.geometry.transforms import make_transform


def _stats(lat_ns) -> dict:
    a = np.asarray(lat_ns, dtype=np.float64) / 1e6
    return {
        "n": int(a.size),
        "p50_ms": float(np.percentile(a, 50)),
        "p95_ms": float(np.percentile(a, 95)),
        "p99_ms": float(np.percentile(a, 99)),
        "mean_ms": float(a.mean()),
        "max_ms": float(a.max()),
    }


def _transforms(n: int) -> list[np.ndarray]:
    rng = np.random.default_rng(7)
    from scipy.spatial.transform import Rotation

    rots = Rotation.random(n, random_state=rng).as_matrix()
    return [make_transform(r, rng.uniform(-300, 300, 3)) for r in rots]


# ------------------------------------------------------------------------------------ endoar
def bench_endoar_transform(n: int) -> dict:
    """send_transform -> receiver thread (t_ns) and -> the source's iterator (yield)."""
    mats = _transforms(n)
    wire, yielded = [], []
    with IGTLServer(0) as srv, IGTLTrackerSource("127.0.0.1", srv.port, tools=["Stylus"], stale_s=1.0) as src:
        if not (src.wait_connected(5.0) and srv.wait_clients(1, 5.0)):
            raise RuntimeError("endoar transform: no connection")
        it = iter(src)
        frame = 0
        for i, m in enumerate(mats + mats[:20]):  # first 20 are warm-up, measured ones follow
            t0 = time.monotonic_ns()
            srv.send_transform("StylusToTracker", m, space="RAS")
            while True:
                s = next(it)
                if s.frame_number > frame and s.pose("Stylus").ok:
                    break
            t1 = time.monotonic_ns()
            frame = s.frame_number
            if i >= 20:
                wire.append(s.t_ns - t0)
                yielded.append(t1 - t0)
        dropped = src.dropped
    return {"to_receiver_thread": _stats(wire), "to_pipeline_iterator": _stats(yielded), "dropped": dropped}


def bench_endoar_image(n: int, image: np.ndarray, verify_crc: bool = True) -> dict:
    """send_image -> last byte read by the receiver thread (t_ns) and -> decoded, in the consumer's hands."""
    arrived, decoded = [], []
    with IGTLServer(0) as srv, IGTLReceiver("127.0.0.1", srv.port, verify_crc=verify_crc) as rx:
        if not (rx.wait_connected(5.0) and srv.wait_clients(1, 5.0)):
            raise RuntimeError("endoar image: no connection")
        seq = 0
        for i in range(n + 10):
            t0 = time.monotonic_ns()
            srv.send_image("Overlay", image)
            got = rx.wait_message("Overlay", seq, 5.0)
            t1 = time.monotonic_ns()
            if got is None:
                raise RuntimeError("endoar image: message lost")
            _msg, t_rx, seq = got
            if i >= 10:
                arrived.append(t_rx - t0)
                decoded.append(t1 - t0)
    return {"to_receiver_thread": _stats(arrived), "to_consumer_decoded": _stats(decoded)}


# ------------------------------------------------------------------------------------ raw socket
def bench_raw_socket(n: int, nbytes: int) -> dict:
    """Same byte count, one message at a time, over one loopback TCP connection."""
    lsock = socket.socket()
    lsock.bind(("127.0.0.1", 0))
    lsock.listen(1)
    tx = socket.create_connection(lsock.getsockname())
    rx, _ = lsock.accept()
    for s in (tx, rx):
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    payload = np.random.default_rng(1).integers(0, 256, nbytes, dtype=np.uint8).tobytes()
    got_t = [0]
    ready = threading.Event()

    def receiver():
        buf = bytearray(nbytes)
        view = memoryview(buf)
        for _ in range(n + 10):
            k = 0
            while k < nbytes:
                k += rx.recv_into(view[k:])
            got_t[0] = time.monotonic_ns()
            ready.set()

    th = threading.Thread(target=receiver, daemon=True)
    th.start()
    lat = []
    for i in range(n + 10):
        ready.clear()
        t0 = time.monotonic_ns()
        tx.sendall(payload)
        if not ready.wait(5.0):
            raise RuntimeError("raw socket: message lost")
        if i >= 10:
            lat.append(got_t[0] - t0)
    th.join(2)
    for s in (tx, rx, lsock):
        s.close()
    return _stats(lat)


# ------------------------------------------------------------------------------------ pyigtl
def bench_pyigtl(n: int, make_message, device: str) -> dict:
    """pyigtl's own server -> client (polling transport)."""
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    srv = pyigtl.OpenIGTLinkServer(port=port, local_server=True)
    client = pyigtl.OpenIGTLinkClient("127.0.0.1", port)
    lat = []
    try:
        deadline = time.monotonic() + 5
        while not (srv.is_connected() and client.is_connected()):
            if time.monotonic() > deadline:
                raise RuntimeError("pyigtl: no connection")
            time.sleep(0.01)
        for i in range(n + 5):
            msg = make_message(i)
            t0 = time.monotonic_ns()
            srv.send_message(msg, wait=False)
            got = client.wait_for_message(device, timeout=5)
            t1 = time.monotonic_ns()
            if got is None:
                raise RuntimeError("pyigtl: message lost")
            if i >= 5:
                lat.append(t1 - t0)
    finally:
        client.stop()
        srv.stop()
        for sig, h in handlers.items():
            signal.signal(sig, h)
    return _stats(lat)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="output folder for igtl.json")
    ap.add_argument("--quick", action="store_true", help="fewer messages (CI smoke)")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    n_tf = 300 if args.quick else 2000
    n_img = 100 if args.quick else 500
    n_py = 50 if args.quick else 200
    t_start = time.perf_counter()

    image = np.random.default_rng(3).integers(0, 256, (256, 256, 3), dtype=np.uint8)
    tf_bytes = len(pyigtl.TransformMessage(np.eye(4), device_name="StylusToTracker").pack())
    img_bytes = len(pyigtl.ImageMessage(image[None], device_name="Overlay").pack())

    result = {
        "machine": {"python": platform.python_version(), "platform": platform.platform(),
                    "processor": platform.processor(), "pyigtl": getattr(pyigtl, "__version__", "?")},
        "quick": args.quick,
        "transform": {
            "message_bytes": tf_bytes,
            "endoar": bench_endoar_transform(n_tf),
            "raw_socket": bench_raw_socket(n_tf, tf_bytes),
            "pyigtl": bench_pyigtl(n_py, lambda i: pyigtl.TransformMessage(np.eye(4), device_name="T"), "T"),
        },
        "image_256x256_rgb": {
            "message_bytes": img_bytes,
            "endoar": bench_endoar_image(n_img, image),
            "endoar_no_crc_check": bench_endoar_image(n_img, image, verify_crc=False),
            "raw_socket": bench_raw_socket(n_img, img_bytes),
            "pyigtl": bench_pyigtl(n_py, lambda i: pyigtl.ImageMessage(image[None], device_name="I"), "I"),
        },
    }
    result["wall_s"] = time.perf_counter() - t_start
    try:
        result["machine"]["load_avg_1min"] = float(open("/proc/loadavg").read().split()[0])
    except OSError:
        pass
    result["machine"]["cpu_count"] = os.cpu_count()
    result["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    out_json = args.out / "igtl.json"
    out_json.write_text(json.dumps(result, indent=2))

    print("== OpenIGTLink loopback latency, send -> receive (ms), one message in flight ==")
    print(f"{'payload':<22} {'path':<34} {'n':>5} {'p50':>8} {'p95':>8} {'p99':>8}")
    rows = [
        ("TRANSFORM", "endoar -> receiver thread", result["transform"]["endoar"]["to_receiver_thread"]),
        ("TRANSFORM", "endoar -> TrackingSample iterator", result["transform"]["endoar"]["to_pipeline_iterator"]),
        ("TRANSFORM", "raw socket, same bytes", result["transform"]["raw_socket"]),
        ("TRANSFORM", "pyigtl server -> client", result["transform"]["pyigtl"]),
        ("IMAGE 256x256 RGB", "endoar -> receiver thread", result["image_256x256_rgb"]["endoar"]["to_receiver_thread"]),
        ("IMAGE 256x256 RGB", "endoar -> consumer, decoded", result["image_256x256_rgb"]["endoar"]["to_consumer_decoded"]),
        ("IMAGE 256x256 RGB", "endoar -> consumer, no CRC check",
         result["image_256x256_rgb"]["endoar_no_crc_check"]["to_consumer_decoded"]),
        ("IMAGE 256x256 RGB", "raw socket, same bytes", result["image_256x256_rgb"]["raw_socket"]),
        ("IMAGE 256x256 RGB", "pyigtl server -> client", result["image_256x256_rgb"]["pyigtl"]),
    ]
    for payload, path, st in rows:
        print(f"{payload:<22} {path:<34} {st['n']:>5} {st['p50_ms']:8.3f} {st['p95_ms']:8.3f} {st['p99_ms']:8.3f}")
    print(f"message sizes: TRANSFORM {tf_bytes} B, IMAGE {img_bytes} B")
    print(f"wall {result['wall_s']:.1f} s, peak RSS {result['peak_rss_mib']:.0f} MiB -> {out_json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
