"""`endoar serve`: the live AR browser UI on the digital twin (FastAPI + uvicorn, imported lazily)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Optional

import typer

from endoar.cli.common import UserError
from endoar.errors import DataError

logger = logging.getLogger(__name__)


def serve(
    host: str = typer.Option("127.0.0.1", "--host", help="Bind address; any non-loopback address needs a token."),
    port: int = typer.Option(8765, "--port", help="TCP port (0: any free port)."),
    token: Optional[str] = typer.Option(None, "--token", help="Access token (generated and printed for a non-loopback host)."),
    scene: str = typer.Option("nasal", "--scene", help="Twin scene: nasal or iladder."),
    size: str = typer.Option("256x256", "--size", help="Image size WIDTHxHEIGHT, px."),
    fps: float = typer.Option(8.0, "--fps", help="Target frame rate of the live view, Hz."),
    image_format: str = typer.Option("jpeg", "--format", help="Streamed frame encoding: jpeg or png."),
    seed: int = typer.Option(0, "--seed", help="Twin seed."),
    plan: Optional[Path] = typer.Option(None, "--plan", help="Plan bundle folder (endoar plan import | export): "
                                                             "the twin flies its airway along its planned path, "
                                                             "draws its structures and targets, and the tri-planar "
                                                             "views cut its volume (--scene is then ignored)."),
) -> None:
    """Serve the live augmented view: click to annotate, drag to draw, layer toggles, warnings, tri-planar views.

    Depth is the twin's true (oracle) depth and the pose the twin's true camera pose.
    """
    from endoar.cli.twin import parse_size

    try:
        import uvicorn

        from endoar.app.server import create_app, is_loopback, new_token
        from endoar.app.session import LiveSession
    except ImportError as exc:
        raise UserError(f"endoar serve needs fastapi and uvicorn ({exc}); pip install fastapi uvicorn websockets") from None
    if scene not in ("nasal", "iladder"):
        raise UserError(f"--scene: expected nasal or iladder, got {scene!r}")
    if image_format not in ("jpeg", "png"):
        raise UserError(f"--format: expected jpeg or png, got {image_format!r}")
    if not 0 <= port <= 65535:
        raise UserError(f"--port: expected 0-65535, got {port}")
    w, h = parse_size(size)
    if not is_loopback(host) and not token:
        token = new_token()
        typer.echo(f"endoar serve: bound to {host}: access token required; generated token: {token}", err=True)
    the_plan = None
    if plan is not None:
        from endoar.anatomy.plan import read_plan
        from endoar.errors import EndoarError

        try:
            the_plan = read_plan(plan)
        except EndoarError as exc:
            raise UserError(f"--plan: {exc}") from None
    what = f"plan {plan}" if plan is not None else f"{scene} twin"
    typer.echo(f"endoar serve: preparing the {what} ({w}x{h}) ...", err=True)
    try:
        session = LiveSession(scene, (w, h), fps=fps, image_format=image_format, seed=seed, plan=the_plan)
    except DataError as exc:
        raise UserError(f"--plan: {exc}") from None
    app = create_app(session, host=host, token=token)
    shown = "localhost" if is_loopback(host) else host
    url = f"http://{shown}:{port}/" + (f"?token={token}" if token else "")
    typer.echo(f"endoar serve: open {url}", err=True)
    try:
        uvicorn.run(app, host=host, port=port, log_level="warning")
    finally:
        session.close()
