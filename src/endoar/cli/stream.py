"""Streams: `endoar convert`, `endoar replay`, `endoar record`, `endoar igtl serve|send|receive`.

A simulated EM session, a PLUS recording and an OpenIGTLink stream are all Sources of TrackingSamples;
these commands move them between files, the network and the recorder with the same code.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Iterable, Optional

import typer

from endoar.cli.common import UserError, emit

logger = logging.getLogger(__name__)

JSON_OPT = typer.Option(False, "--json", help="Print exactly one JSON object on stdout.")

igtl_app = typer.Typer(help="OpenIGTLink: serve to / receive from 3D Slicer and PLUS Server.", no_args_is_help=True)


def convert(
    in_path: Path = typer.Argument(..., help="Input: .mcap, .igs.mha, .igs.nrrd or .tum."),
    out_path: Path = typer.Argument(..., help="Output, format by suffix."),
    tool: Optional[str] = typer.Option(None, "--tool", help="The one tool for TUM output (default: the only one)."),
    reference: Optional[str] = typer.Option(None, "--reference", help="PLUS: keep <X>To<reference> transforms as tools X."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing output file."),
    as_json: bool = JSON_OPT,
) -> None:
    """Convert tracking recordings between MCAP, PLUS sequence files and TUM trajectories.

    Refuses (exit 2) an input holding a non-rigid pose (flagged INVALID: scaled, sheared, last row not
    0 0 0 1) rather than dropping the scale; TUM output leaves out samples whose tool is not OK (n_written).

    JSON keys: in_path, out_path, in_format, out_format, n_samples, n_written, tools.
    """
    from endoar.io.convert import convert as do_convert

    if not in_path.is_file():
        raise UserError(f"{in_path}: file not found")
    emit(do_convert(in_path, out_path, tool=tool, reference=reference, overwrite=overwrite).to_dict(), as_json, title="convert")


def _summarise(samples: Iterable, forward=None, limit_s: float | None = None) -> dict:
    """Consume tracking samples (optionally forwarding each to a sink); count per-tool status."""
    from endoar.streams.records import TrackingSample

    counts: dict[str, dict[str, int]] = {}
    n = 0
    t_first = t_last = None
    start = time.monotonic()
    for sample in samples:
        if not isinstance(sample, TrackingSample):
            continue
        n += 1
        t_first = sample.t_ns if t_first is None else t_first
        t_last = sample.t_ns
        for name, pose in sample.tools.items():
            per = counts.setdefault(name, {})
            per[pose.status.value] = per.get(pose.status.value, 0) + 1
        if forward is not None:
            forward(sample)
        if limit_s is not None and time.monotonic() - start >= limit_s:
            break
    span = 0.0 if t_first is None else (t_last - t_first) * 1e-9
    return {"n_samples": n, "duration_s": span, "rate_hz": (n - 1) / span if span > 0 else 0.0, "tools": counts}


def replay(
    recording: Path = typer.Argument(..., help="Recording: .mcap, .igs.mha / .igs.nrrd or .tum."),
    speed: Optional[float] = typer.Option(None, "--speed", min=0.01, max=1000.0, help="Replay speed (1 = recorded); default as fast as possible."),
    igtl_port: Optional[int] = typer.Option(None, "--igtl-port", min=0, max=65535, help="Also serve the poses over OpenIGTLink on this port."),
    as_json: bool = JSON_OPT,
) -> None:
    """Replay a recording as a live Source (MCAP natively; PLUS/TUM via conversion) and summarise it.

    Poses that are not rigid are counted as INVALID. An MCAP file is recovered chunk by chunk: corrupt chunks
    are skipped, a torn end stops the replay there.

    JSON keys: n_samples, duration_s, rate_hz, tools {tool: {status: count}}, source, truncated (the file ends
    early: killed recorder, partial copy), corrupt_chunks (damaged chunks skipped; the others were replayed).
    """
    from endoar.io.convert import read_tracking_any, tracking_format
    from endoar.io.mcap import McapReplay

    if not recording.is_file():
        raise UserError(f"{recording}: file not found")
    if speed is not None and speed <= 0:
        raise UserError(f"--speed must be > 0, got {speed}")
    fmt = tracking_format(recording)
    server = None
    if igtl_port is not None:
        from endoar.devices.igtl import IGTLServer

        server = IGTLServer(port=igtl_port).start()
    try:
        if fmt == "mcap":
            with McapReplay(recording, topics=["/tracking"], speed=speed) as source:
                result = _summarise(source, forward=server.write if server else None)
            integrity = {"truncated": source.truncated, "corrupt_chunks": source.corrupt_chunks}
        else:
            samples = read_tracking_any(recording)  # PLUS/TUM readers refuse a truncated or corrupt file
            result = _summarise(_paced(samples, speed), forward=server.write if server else None)
            integrity = {"truncated": False, "corrupt_chunks": 0}
    finally:
        if server is not None:
            server.close()
    result["source"] = fmt
    result.update(integrity)
    emit(result, as_json, title="replay")


def _paced(samples, speed: float | None):
    """Release samples at their recorded spacing divided by `speed` (None: at once)."""
    if speed is None or not samples:
        yield from samples
        return
    t0, start = samples[0].t_ns, time.monotonic_ns()
    for s in samples:
        delay = (s.t_ns - t0) / speed - (time.monotonic_ns() - start)
        if delay > 0:
            time.sleep(delay * 1e-9)
        yield s


def record(
    out: Path = typer.Argument(..., help="Output .mcap recording."),
    source: str = typer.Option("igtl", "--source", help="igtl (a PLUS Server / OpenIGTLink peer) or a recording to re-record."),
    host: str = typer.Option("127.0.0.1", "--host", help="OpenIGTLink server host (--source igtl)."),
    port: int = typer.Option(18944, "--port", min=1, max=65535, help="OpenIGTLink server port (--source igtl)."),
    duration_s: float = typer.Option(10.0, "--duration", min=0.01, max=86400.0, help="Seconds to record."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing output file."),
    as_json: bool = JSON_OPT,
) -> None:
    """Record tracking streams to crash-safe MCAP (readable by Foxglove; see docs/recording_format.md).

    Nothing is destroyed: the output may not be the --source file, and with --overwrite the new recording is
    written beside the old one and replaces it only when it is complete (a failed or interrupted run leaves the
    old file as it was and the partial one as OUT.partial.mcap). With --source igtl, a server that never answers
    within --duration is an error (exit 2), and no empty recording is left behind.

    JSON keys: out, n_samples, duration_s, rate_hz, tools; with --source igtl also connected (a server answered),
    reconnects, last_error.
    """
    import os

    from endoar.io.mcap import McapRecorder

    if duration_s <= 0:
        raise UserError(f"--duration must be > 0, got {duration_s}")
    path = None
    if source != "igtl":
        path = Path(source)
        if not path.is_file():
            raise UserError(f"--source: expected 'igtl' or a recording file, got {source!r}")
        if out.exists() and os.path.samefile(out, path):
            raise UserError(f"--source: {source} is the output file itself; record into another file")
    if out.exists() and not overwrite:
        raise UserError(f"{out}: already exists (pass --overwrite to replace it)")
    if out.exists() and out.is_dir():
        raise UserError(f"{out}: is a folder")
    target = out.with_name(f"{out.stem}.partial{out.suffix}") if out.exists() else out
    extra: dict = {}
    try:
        with McapRecorder(target, overwrite=target != out) as recorder:
            if path is None:
                from endoar.devices.igtl import IGTLTrackerSource

                with IGTLTrackerSource(host, port) as src:
                    result = _summarise(src, forward=recorder.write_tracking, limit_s=duration_s)
                    extra = {"connected": src.receiver.n_connections > 0, "reconnects": src.reconnects,
                             "last_error": src.last_error}
            else:
                from endoar.io.convert import read_tracking_any

                result = _summarise(read_tracking_any(path), forward=recorder.write_tracking)
    except BaseException:
        if target != out:
            logger.warning("record: the old %s is kept; the partial recording is %s", out, target)
        raise
    if path is None and not extra["connected"]:
        target.unlink(missing_ok=True)  # nothing was recorded: leave no empty file behind
        raise UserError(f"--host/--port: no OpenIGTLink server answered at {host}:{port} within {duration_s:g} s"
                        f" ({extra['last_error'] or 'no connection'})")
    if target != out:
        os.replace(target, out)
    emit({"out": str(out), **result, **extra}, as_json, title="record")


@igtl_app.command("serve")
def igtl_serve(
    recording: Path = typer.Argument(..., help="Recording to stream as TRANSFORM messages (.mcap, .igs.mha, .tum)."),
    port: int = typer.Option(18944, "--port", min=0, max=65535, help="TCP port (3D Slicer connects as a client; 0: any free port)."),
    host: str = typer.Option("127.0.0.1", "--host", help="Interface to bind (127.0.0.1 = this machine only)."),
    speed: float = typer.Option(1.0, "--speed", min=0.01, max=1000.0, help="Replay speed."),
    wait_client_s: float = typer.Option(0.0, "--wait-client", min=0.0, max=3600.0, help="Wait up to this long for a client before streaming."),
    as_json: bool = JSON_OPT,
) -> None:
    """Serve a recording's poses over OpenIGTLink (Slicer: OpenIGTLinkIF client to this port).

    JSON keys: port, n_samples, duration_s, rate_hz, tools, n_clients.
    """
    from endoar.devices.igtl import IGTLServer
    from endoar.io.convert import read_tracking_any

    if not recording.is_file():
        raise UserError(f"{recording}: file not found")
    samples = read_tracking_any(recording)
    server = IGTLServer(port=port, host=host).start()
    try:
        if wait_client_s > 0:
            server.wait_clients(1, wait_client_s)
        result = _summarise(_paced(samples, speed), forward=server.write)
        result.update(port=server.port, n_clients=server.n_accepted)
    finally:
        server.close()
    emit(result, as_json, title="igtl serve")


@igtl_app.command("send")
def igtl_send(
    host: str = typer.Option("127.0.0.1", "--host", help="OpenIGTLink server (e.g. 3D Slicer in server mode)."),
    port: int = typer.Option(18944, "--port", min=1, max=65535, help="Server port."),
    name: str = typer.Option(..., "--name", help="Device name (Slicer node name)."),
    transform: Optional[Path] = typer.Option(None, "--transform", help="4x4 text file to send as TRANSFORM (LPS, mm)."),
    points: Optional[Path] = typer.Option(None, "--points", help="N x 3 text file to send as POINT (LPS, mm)."),
    timeout_s: float = typer.Option(3.0, "--timeout", min=0.01, max=600.0, help="Give up connecting after this long."),
    as_json: bool = JSON_OPT,
) -> None:
    """Send one TRANSFORM or POINT message to an OpenIGTLink server.

    JSON keys: name, type, sent.
    """
    from endoar.devices.igtl import IGTLClientSender
    from endoar.io.text import read_matrix_file, read_points

    if (transform is None) == (points is None):
        raise UserError("give exactly one of --transform FILE or --points FILE")
    sender = IGTLClientSender(host, port).start()
    try:
        if not sender.wait_connected(timeout_s):
            raise UserError(f"no OpenIGTLink server at {host}:{port} within {timeout_s} s")
        if transform is not None:
            sender.send_transform(name, read_matrix_file(transform))
            kind = "TRANSFORM"
        else:
            pts = read_points(points)
            sender.send_points(name, [f"{name}-{i}" for i in range(len(pts))], pts)
            kind = "POINT"
        deadline = time.monotonic() + timeout_s
        while sender.n_sent < 1 and time.monotonic() < deadline:
            time.sleep(0.005)
        sent = sender.n_sent >= 1
    finally:
        sender.close()
    emit({"name": name, "type": kind, "sent": bool(sent)}, as_json, title="igtl send")


@igtl_app.command("receive")
def igtl_receive(
    host: str = typer.Option("127.0.0.1", "--host", help="PLUS Server / OpenIGTLink server host."),
    port: int = typer.Option(18944, "--port", min=1, max=65535, help="Server port."),
    duration_s: float = typer.Option(5.0, "--duration", min=0.01, max=86400.0, help="Seconds to listen."),
    as_json: bool = JSON_OPT,
) -> None:
    """Receive TRANSFORM streams (PLUS Server or any tracker) and summarise per-tool status.

    JSON keys: n_samples, duration_s, rate_hz, tools, connected, reconnects.
    """
    from endoar.devices.igtl import IGTLTrackerSource

    with IGTLTrackerSource(host, port) as src:
        result = _summarise(src, limit_s=duration_s)
        result.update(connected=src.connected, reconnects=src.reconnects)
    emit(result, as_json, title="igtl receive")
