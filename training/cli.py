"""``train``: crater detector training."""

from __future__ import annotations

import typer

from stella.cli_support import make_main

app = typer.Typer(help="Train the crater detection algorithm (Mask R-CNN, MobileNetV2 backbone).",
                  no_args_is_help=True, add_completion=False)


@app.callback()
def _group() -> None:
    """Training tools."""


main = make_main(app)
