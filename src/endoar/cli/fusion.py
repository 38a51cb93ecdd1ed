"""`endoar fusion elm`: the FBG -> tip-pose extreme learning machine (thesis section 3.2.2) on a robot recording."""

from __future__ import annotations

import typer

app = typer.Typer(help="FBG pose model and visual-strain fusion (thesis chapter 3).", no_args_is_help=True)
