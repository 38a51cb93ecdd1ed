"""What every command shares: JSON-or-summary output, logging set-up, user-error handling.

Contract (DESIGN.md section 6): a human summary by default; with `--json` exactly one JSON object on
stdout; a user's mistake gives one line on stderr and exit code 2, no traceback; other failures exit 1.
"""

from __future__ import annotations

import json
import logging
import math
import sys
from typing import Any

import numpy as np

from endoar.errors import EndoarError
from endoar.jsonable import to_jsonable  # noqa: F401 - re-exported for the commands

logger = logging.getLogger(__name__)

EXIT_BAD_INPUT = 2
EXIT_FAILURE = 1


class UserError(Exception):
    """Raised by commands for bad arguments; printed as one line, exit 2."""


def configure_logging(verbose: int = 0, quiet: bool = False) -> None:
    level = logging.WARNING if not verbose else (logging.INFO if verbose == 1 else logging.DEBUG)
    if quiet:
        level = logging.ERROR
    logging.basicConfig(level=level, stream=sys.stderr, format="%(levelname)s %(name)s: %(message)s")


def emit(result: dict, as_json: bool, title: str = "") -> None:
    """Print `result` as one JSON object (as_json) or as a readable summary table."""
    data = to_jsonable(result)
    if as_json:
        sys.stdout.write(json.dumps(data) + "\n")
        sys.stdout.flush()
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title=title or None, show_header=False, box=None, pad_edge=False)
    table.add_column(style="bold cyan")
    table.add_column()
    for key, value in data.items():
        table.add_row(key, _format_value(value))
    Console().print(table)


def _format_value(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, list) and value and isinstance(value[0], list):
        return "\n".join("  ".join(f"{x: .5f}" if isinstance(x, float) else str(x) for x in row) for row in value)
    if isinstance(value, list):
        return "[" + ", ".join(f"{x:.4g}" if isinstance(x, float) else str(x) for x in value) + "]"
    return str(value)


def fail(message: str, code: int = EXIT_BAD_INPUT) -> None:
    """One line on stderr, then exit."""
    sys.stderr.write(f"endoar: error: {message.splitlines()[0] if message else 'failed'}\n")
    sys.stderr.flush()
    raise SystemExit(code)


def bad_input_types() -> tuple[type[BaseException], ...]:
    """Exceptions that mean 'the user's input is wrong' (exit 2)."""
    return (UserError, EndoarError, FileNotFoundError, FileExistsError, IsADirectoryError, NotADirectoryError,
            PermissionError, ValueError)
