"""`endoar serve`: the live AR browser UI on the digital twin, through the live AR chain (EM pose, network depth;
FastAPI + uvicorn, imported lazily) - or, with `--video ... --tracker ...`, on the devices `endoar ar run` uses
(the same flags, parsed by the same `endoar.cli.ar.open_devices`).

The port is bound here, before the twin is built, so a busy port or a foreign address is one line on stderr and
exit 2. The first SIGINT / SIGTERM shuts the server down: open connections get `SHUTDOWN_GRACE_S` to finish,
then the render loop stops. Access rules and limits: docs/security.md, "Browser UI".
"""

from __future__ import annotations

import contextlib
import errno
import logging
import signal
import socket
import threading
from pathlib import Path
from typing import Optional

import typer

from endoar.cli.ar import (CAMERA_HELP, CAMERA_LATENCY_OPTION, HANDEYE_HELP, LATENCY_OPTION, MODEL_HELP,
                           REGISTRATION_HELP, TOOL_OPTION, TRACKER_HELP, UNDISTORT_OPTION, VIDEO_HELP,
                           check_model_option)
from endoar.cli.common import UserError
from endoar.errors import DataError

logger = logging.getLogger(__name__)

#: Seconds open connections get to finish on shut-down before they are cancelled.
SHUTDOWN_GRACE_S = 2
#: Most concurrent HTTP connections and WebSockets (503 beyond), largest WebSocket message from a client, bytes.
MAX_CONNECTIONS = 64
MAX_WS_MESSAGE_BYTES = 64 * 1024


@contextlib.contextmanager
def _quiet_sigterm():
    """While serving, SIGTERM outside uvicorn's own handler does nothing: uvicorn shuts down on the first SIGTERM,
    then re-raises it to the handler it found (this one), so the command returns and cleans up (exit 0) instead
    of being killed half-way."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, lambda signum, frame: None)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def bind_socket(host: str, port: int) -> socket.socket:
    """A TCP socket bound to (host, port), not yet listening (uvicorn listens on it).

    Raises:
        UserError: the port is in use, the address is not this machine's, or the host name does not resolve.
    """
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except (socket.gaierror, UnicodeError) as exc:
        raise UserError(f"--host: cannot resolve {host!r} ({exc})") from None
    family, kind, proto, _, address = infos[0]
    sock = socket.socket(family, kind, proto)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn: re-bind over TIME_WAIT
        if family == socket.AF_INET6:
            sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 0)
        sock.bind(address)
    except OSError as exc:
        sock.close()
        if exc.errno == errno.EADDRINUSE:
            raise UserError(f"--port: {port} is already in use on {host} (pick another, or 0 for any free port)") from None
        if exc.errno in (errno.EADDRNOTAVAIL, errno.EAFNOSUPPORT):
            raise UserError(f"--host: {host!r} is not an address of this machine ({exc.strerror})") from None
        if exc.errno == errno.EACCES:
            raise UserError(f"--port: binding to port {port} is not permitted (ports below 1024 need privileges)") from None
        raise UserError(f"--host/--port: cannot bind to {host}:{port} ({exc.strerror or exc})") from None
    return sock


def serve(
    host: str = typer.Option("127.0.0.1", "--host", help="Bind address; any non-loopback address needs a token."),
    port: int = typer.Option(8765, "--port", min=0, max=65535, help="TCP port (0: any free port)."),
    token: Optional[str] = typer.Option(None, "--token", help="Access token (generated and printed for a non-loopback host)."),
    scene: str = typer.Option("nasal", "--scene", help="Twin scene: nasal or iladder."),
    size: str = typer.Option("256x256", "--size", help="Image size WIDTHxHEIGHT, px."),
    fps: float = typer.Option(8.0, "--fps", min=0.5, max=60.0, help="Target frame rate of the live view, Hz."),
    image_format: str = typer.Option("jpeg", "--format", help="Streamed frame encoding: jpeg or png."),
    seed: int = typer.Option(0, "--seed", min=0, max=2**32 - 1, help="Twin seed."),
    plan: Optional[Path] = typer.Option(None, "--plan", help="Plan bundle folder (endoar plan import | export): "
                                                             "the twin flies its airway along its planned path, "
                                                             "draws its structures and targets, and the tri-planar "
                                                             "views cut its volume (--scene is then ignored)."),
    allow_host: Optional[list[str]] = typer.Option(None, "--allow-host",
                                                   help="A further host name the UI is reached by (repeatable); "
                                                        "requests naming any other Host are refused (403)."),
    depth: str = typer.Option("fused", "--depth",
                              help="Depth the chain uses: fused, thesis or raw (depth networks, committed weights) "
                                   "or oracle (the twin's true depth + 0.1 mm noise; no network; the twin only); "
                                   "with --video also none."),
    video: Optional[str] = typer.Option(None, "--video", help=VIDEO_HELP + " Serves these devices instead of the "
                                                                         "twin (as endoar ar run; needs --tracker, "
                                                                         "--camera, --handeye, --registration)."),
    tracker: Optional[str] = typer.Option(None, "--tracker", help=TRACKER_HELP + " With --video."),
    camera: Optional[Path] = typer.Option(None, "--camera", help=CAMERA_HELP + " With --video."),
    handeye: Optional[Path] = typer.Option(None, "--handeye", help=HANDEYE_HELP + " With --video."),
    registration: Optional[Path] = typer.Option(None, "--registration", help=REGISTRATION_HELP + " With --video."),
    tool: str = TOOL_OPTION,
    latency_ms: float = LATENCY_OPTION,
    camera_latency_ms: float = CAMERA_LATENCY_OPTION,
    undistort: bool = UNDISTORT_OPTION,
    model: Optional[Path] = typer.Option(None, "--model", help=MODEL_HELP),
) -> None:
    """Serve the live augmented view: click to annotate, drag to draw, layer toggles, warnings, tri-planar views.

    The twin runs through the live AR chain (`endoar.pipeline.build.twin_runner`): the pose comes from a
    simulated EM tracker (80 ms latency, Aurora-like noise) through the hand-eye, camera, phantom registration
    and latency that the twin calibration workflow estimates at start-up (a few seconds, logged), and the
    depth from a depth network (--depth, default fused). The page names the depth and pose it shows, and a
    "truth" layer (off by default) draws the twin's ground truth of each annotation beside endoar's; the
    latency and pose age are modelled (the twin's simulated clock). Only pages served by this server may use
    it (Host and Origin checked); off loopback a token is required. Limits: request body 64 KiB, 500 drag
    samples per polyline, 500 points per polyline (1 mm spacing, coarser beyond), 200 annotations and 2000
    points in all (docs/security.md).

    With --video, --tracker, --camera, --handeye and --registration (and optionally --tool, --latency-ms,
    --camera-latency-ms, --undistort, --depth fused|thesis|raw|none, --plan) the view runs on those devices
    through `endoar.pipeline.build.device_runner`, exactly as `endoar ar run` (wall clock, threads): the page
    names the tracker (``pose_source`` igtl / replay / ...) and the depth, latencies are measured, there is no
    truth layer and no error figure (null), and the state's ``sources`` says when the video ended or a source
    failed (the stale banner when the tracker drops out). --size, --scene and --seed do not apply then.
    """
    from endoar.cli.twin import parse_size

    try:
        import uvicorn  # noqa: F401 - checked here: a missing one is one line, before anything is built

        from endoar.app.server import is_loopback, new_token
        from endoar.app.session import LiveSession
    except ImportError as exc:
        raise UserError(f"endoar serve needs fastapi and uvicorn ({exc}); pip install fastapi uvicorn websockets") from None
    device_flags = {"--video": video, "--tracker": tracker, "--camera": camera, "--handeye": handeye,
                    "--registration": registration}
    on_devices = any(v is not None for v in device_flags.values())
    if on_devices:
        missing = [k for k, v in device_flags.items() if v is None]
        if missing:
            raise UserError(f"{missing[0]}: serving devices needs {', '.join(device_flags)} (as endoar ar run); "
                            f"missing {', '.join(missing)}")
        if depth not in ("fused", "thesis", "raw", "none"):
            raise UserError(f"--depth: expected fused, thesis, raw or none with --video (oracle needs the twin's "
                            f"truth), got {depth!r}")
    if scene not in ("nasal", "iladder"):
        raise UserError(f"--scene: expected nasal or iladder, got {scene!r}")
    if not on_devices and depth not in ("fused", "thesis", "raw", "oracle"):
        raise UserError(f"--depth: expected fused, thesis, raw or oracle, got {depth!r}")
    check_model_option(model, depth)
    if image_format not in ("jpeg", "png"):
        raise UserError(f"--format: expected jpeg or png, got {image_format!r}")
    if not 0 <= port <= 65535:
        raise UserError(f"--port: expected 0-65535, got {port}")
    if not 0.5 <= fps <= 60.0:  # also refuses nan
        raise UserError(f"--fps: expected a rate in [0.5, 60] Hz, got {fps}")
    w, h = parse_size(size)
    if not is_loopback(host) and not token:
        token = new_token()
        typer.echo(f"endoar serve: bound to {host}: access token required; generated token: {token}", err=True)
    the_plan = None
    if plan is not None and not on_devices:  # on devices `open_devices` reads it
        from endoar.anatomy.plan import read_plan
        from endoar.errors import EndoarError

        try:
            the_plan = read_plan(plan)
        except EndoarError as exc:
            raise UserError(f"--plan: {exc}") from None
    sock = bind_socket(host, port)  # before the twin is built: a busy port fails fast
    try:
        port = sock.getsockname()[1]
        if on_devices:
            session = _device_session(video, tracker, camera, handeye, registration, tool=tool,
                                      latency_ms=latency_ms, camera_latency_ms=camera_latency_ms, depth=depth,
                                      undistort=undistort, plan=plan, fps=fps, image_format=image_format, model=model)
            _serve(session, sock, host, port, token, allow_host)
            return
        what = f"plan {plan}" if plan is not None else f"{scene} twin"
        typer.echo(f"endoar serve: preparing the {what} ({w}x{h}, {depth} depth, EM pose; calibrating the twin) "
                   "...", err=True)
        try:
            session = LiveSession(scene, (w, h), fps=fps, image_format=image_format, seed=seed, plan=the_plan,
                                  depth=depth, depth_model=model)
        except DataError as exc:
            text = str(exc)
            option = "--depth" if text.startswith("depth") else "--plan" if plan is not None else "--scene"
            raise UserError(f"{option}: {text}") from None
        try:
            c = session.calibration.summary
            lat, reg = c["latency"], c["registration"]
            typer.echo(f"endoar serve: twin calibration ({session.calibration.seconds:.1f} s): hand-eye error "
                       f"{c['handeye']['rotation_error_deg']:.2f} deg / {c['handeye']['translation_error_mm']:.2f} mm, "
                       f"latency {'estimated %.1f ms' % lat['estimate_ms'] if lat['estimate_ms'] is not None else 'true'}"
                       f" (tracker {lat['true_ms']:.0f} ms), registration "
                       f"{'FRE %.2f mm' % reg['fre_mm'] if 'fre_mm' in reg else reg['source']}; "
                       f"depth {depth}, pose EM", err=True)
        except BaseException:
            session.close()
            raise
        _serve(session, sock, host, port, token, allow_host)
    finally:
        sock.close()


def _serve(session, sock: socket.socket, host: str, port: int, token: Optional[str], allow_host) -> None:
    """Serve `session` on the bound `sock` until SIGINT / SIGTERM; the session is closed afterwards."""
    import uvicorn

    from endoar.app.server import create_app, is_loopback

    try:
        app = create_app(session, host=host, token=token, allowed_hosts=allow_host or ())
        config = uvicorn.Config(app, log_level="warning", timeout_graceful_shutdown=SHUTDOWN_GRACE_S,
                                limit_concurrency=MAX_CONNECTIONS, ws_max_size=MAX_WS_MESSAGE_BYTES,
                                proxy_headers=False, server_header=False)
        shown = "localhost" if is_loopback(host) else (f"[{host}]" if ":" in host else host)
        url = f"http://{shown}:{port}/" + (f"?token={token}" if token else "")
        typer.echo(f"endoar serve: open {url}", err=True)
        with _quiet_sigterm():
            try:
                uvicorn.Server(config).run(sockets=[sock])
            except KeyboardInterrupt:  # uvicorn re-raises the SIGINT it shut down on: not an error
                pass
        typer.echo("endoar serve: stopped", err=True)
    finally:
        session.close()


def _device_session(video: str, tracker: str, camera: Path, handeye: Path, registration: Path, *, tool: str,
                    latency_ms: float, camera_latency_ms: float, depth: str, undistort: bool, plan: Optional[Path],
                    fps: float, image_format: str, model: Optional[Path] = None):
    """A LiveSession on the devices of `endoar ar run`'s flags (`endoar.cli.ar.open_devices`), not started.

    Raises:
        UserError: a flag, a file or a device is wrong (nothing is left open)."""
    from endoar.app.session import LiveSession
    from endoar.cli.ar import open_devices
    from endoar.errors import EndoarError

    typer.echo(f"endoar serve: opening the devices (video {video}, tracker {tracker}, {depth} depth) ...", err=True)
    dev = open_devices(video, tracker, camera, handeye, registration, tool=tool, latency_ms=latency_ms,
                       camera_latency_ms=camera_latency_ms, depth=depth, undistort=undistort, plan=plan, model=model)
    calibration = {"source": "given (files)", "camera": str(camera), "handeye": str(handeye),
                   "registration": str(registration), "latency_compensated_ms": float(latency_ms),
                   "camera_latency_ms": float(camera_latency_ms), "undistort": bool(undistort), "tool": str(tool)}
    try:
        session = LiveSession.from_devices(dev.runner_options(), fps=fps, image_format=image_format, plan=dev.plan,
                                           anatomy=dev.anatomy, calibration=calibration,
                                           sources={"video": str(video), "tracker": str(tracker)})
    except (EndoarError, ValueError, TypeError) as exc:
        dev.close()
        raise UserError(f"--video/--tracker: {exc}") from None
    except BaseException:
        dev.close()
        raise
    w, h = session.camera.image_size
    typer.echo(f"endoar serve: devices ready: video {w}x{h} px, pose {dev.pose_source} ({tracker}), depth {depth}, "
               f"latency compensated {latency_ms:.0f} ms", err=True)
    return session
