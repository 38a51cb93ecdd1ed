"""The `endoar` command: `endoar calibrate ...`, `endoar register ...`, `endoar demo`, ...

Sub-apps are imported here (each keeps its heavy imports inside its commands, so `endoar --help` is fast).
"""

from __future__ import annotations

import functools
import logging
import math
import sys
import warnings
from typing import List, Optional

import typer
import typer.main

from endoar import __version__
from endoar.cli.common import EXIT_BAD_INPUT, EXIT_FAILURE, bad_input_types, configure_logging, fail

logger = logging.getLogger(__name__)

app = typer.Typer(
    name="endoar",
    help="AR surgical guidance for transnasal endoscopy: calibration, registration, digital twin, tracking, depth, AR.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"endoar {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    verbose: int = typer.Option(0, "--verbose", "-v", count=True, help="More log output on stderr (-vv for debug)."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="Only errors on stderr."),
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version."),
) -> None:
    configure_logging(verbose, quiet)


def _register_subapps() -> None:
    from endoar.cli import calibrate, demo, register, stream, track

    app.add_typer(calibrate.app, name="calibrate")
    app.add_typer(register.app, name="register")
    app.command("convert")(stream.convert)
    app.command("replay")(stream.replay)
    app.command("record")(stream.record)
    app.add_typer(stream.igtl_app, name="igtl")
    app.add_typer(track.app, name="track")
    app.command("demo")(demo.demo)
    try:  # later layers register themselves when present
        from endoar.cli import twin

        app.add_typer(twin.app, name="twin")
    except ImportError as exc:  # pragma: no cover - only while a layer is missing
        logger.debug("twin commands unavailable: %s", exc)
    try:
        from endoar.cli import depth

        app.add_typer(depth.app, name="depth")
    except ImportError as exc:  # pragma: no cover - only while a layer is missing
        logger.debug("depth commands unavailable: %s", exc)
    try:
        from endoar.cli import style

        app.add_typer(style.app, name="style")
    except ImportError as exc:  # pragma: no cover - only while a layer is missing
        logger.debug("style commands unavailable: %s", exc)
    try:
        from endoar.cli import ar

        app.add_typer(ar.app, name="ar")
    except ImportError as exc:  # pragma: no cover - only while a layer is missing
        logger.debug("ar commands unavailable: %s", exc)
    try:  # chapter 3: the soft robot twin and the FBG pose model
        from endoar.cli import fusion, robot

        app.add_typer(robot.app, name="robot")
        app.add_typer(fusion.app, name="fusion")
    except ImportError as exc:  # pragma: no cover - only while a layer is missing
        logger.debug("robot / fusion commands unavailable: %s", exc)
    try:  # monocular visual odometry (the camera pose source of chapter 3)
        from endoar.cli import slam

        app.add_typer(slam.app, name="slam")
    except ImportError as exc:  # pragma: no cover - only while a layer is missing
        logger.debug("slam commands unavailable: %s", exc)
    try:  # patient plan bundles (volume, structures, markups)
        from endoar.cli import plan

        app.add_typer(plan.app, name="plan")
    except ImportError as exc:  # pragma: no cover - only while a layer is missing
        logger.debug("plan commands unavailable: %s", exc)
    try:  # the browser UI (its FastAPI / uvicorn imports stay inside the command)
        from endoar.cli import serve

        app.command("serve")(serve.serve)
    except ImportError as exc:  # pragma: no cover - only while a layer is missing
        logger.debug("serve command unavailable: %s", exc)


_register_subapps()


def _finite_check(callback):
    """A parameter callback that refuses NaN / inf before any work starts, then runs the option's own callback."""
    def check(ctx, param, value):
        values = value if isinstance(value, (list, tuple)) else [value]
        for v in values:
            if isinstance(v, float) and not math.isfinite(v):
                raise typer.BadParameter(f"expected a finite number, got {v}", ctx=ctx, param=param)
        return callback(ctx, param, value) if callback is not None else value
    return check


def _walk(command):
    if hasattr(command, "commands"):
        for sub in command.commands.values():
            yield from _walk(sub)
    else:
        yield command


@functools.lru_cache(maxsize=1)
def _command():
    """The click command tree of `app`, built once, every float option checked finite (issue 11: a NaN duration
    never ended, inf sizes tried to allocate TiB); ranges are each option's own `min` / `max`."""
    command = typer.main.get_command(app)
    for leaf in _walk(command):
        for param in leaf.params:
            annotation = getattr(getattr(param, "type_descriptor", None), "annotation", None)
            if annotation in (float, Optional[float], List[float], Optional[List[float]]):
                param.callback = _finite_check(param.callback)
    return command


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """Python warnings (numpy's on empty files, ...) go to the log at INFO, not to stderr: the one-line contract."""
    logging.getLogger("py.warnings").info("%s: %s", category.__name__, message)


def main(argv: list[str] | None = None) -> int:
    """Entry point: run the typer app; user errors -> one stderr line, exit 2; others -> exit 1."""
    try:
        return _main(argv)
    except SystemExit as exc:  # from fail(): the message is already on stderr
        return int(exc.code) if isinstance(exc.code, int) else 1


def _main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else list(argv)
    if not args or args[-1] in ("--help", "-h"):
        return _run_standalone(args)  # help text is the one multi-line answer users ask for
    warnings.showwarning = _show_warning
    try:
        result = _command().main(args=args, prog_name="endoar", standalone_mode=False)
        if isinstance(result, int) and result:
            return result
    except typer.Exit as exc:
        return int(exc.exit_code or 0)
    except typer.Abort:
        fail("aborted", EXIT_FAILURE)
    except typer.TyperException as exc:  # usage errors from the CLI parser (typer's vendored click)
        if type(exc).__name__ == "NoArgsIsHelpError":
            return 0  # the parser has already printed the help
        message = exc.format_message() if hasattr(exc, "format_message") else str(exc)
        fail(" ".join(message.split()), int(getattr(exc, "exit_code", EXIT_BAD_INPUT) or EXIT_BAD_INPUT))
    except SystemExit as exc:
        return int(exc.code or 0) if not isinstance(exc.code, str) else 1
    except bad_input_types() as exc:
        logger.debug("bad input", exc_info=True)
        fail(f"{exc}", EXIT_BAD_INPUT)
    except Exception as exc:  # an internal failure: say so on one line, keep the traceback at debug level
        logger.debug("internal error", exc_info=True)
        fail(f"internal error: {type(exc).__name__}: {exc}", EXIT_FAILURE)
    return 0


def _run_standalone(args: list[str]) -> int:
    try:
        app(args=args)
    except SystemExit as exc:
        return int(exc.code or 0) if not isinstance(exc.code, str) else 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
