"""Command-line interface (typer). One module per command group; heavy imports happen inside commands."""
