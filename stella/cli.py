"""``stella``: the navigation pipeline and its evaluator."""

from __future__ import annotations

import typer

from stella.cli_support import make_main

app = typer.Typer(help="Crater-based navigation: identify craters, estimate poses, determine the orbit, evaluate.",
                  no_args_is_help=True, add_completion=False)


@app.callback()
def _group() -> None:
    """STELLA pipeline tools."""


main = make_main(app)
