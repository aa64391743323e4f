"""Glue shared by the four command-line tools: one-line errors, no tracebacks."""

from __future__ import annotations

import sys
from typing import Callable

import typer

from stella.errors import StellaError


def run_app(app: typer.Typer, argv: list[str] | None = None) -> None:
    """Run a typer app; a :class:`StellaError` prints ``error: <message>`` and exits 2."""
    try:
        app(args=argv, standalone_mode=True)
    except StellaError as exc:
        message = " ".join(str(exc).split())  # one line, always
        typer.echo(f"error: {message}", err=True)
        sys.exit(2)


def make_main(app: typer.Typer) -> Callable[[], None]:
    """Entry point for ``[project.scripts]``."""

    def main() -> None:
        run_app(app)

    return main
