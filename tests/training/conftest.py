"""Fixtures of the crater-detector tests: the smoke dataset and one smoke-trained checkpoint.

Both are made once per session (``datagen dataset --config configs/smoke.yaml``, about 10 s;
``train cda --config configs/train_cda_smoke.yaml``, about 10 s) and shared by every test here.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from stella.cli_support import run_app

REPO = Path(__file__).resolve().parents[2]
CONFIGS = REPO / "configs"
SMOKE_TRAIN_CONFIG = CONFIGS / "train_cda_smoke.yaml"


def run_ok(app, argv: list[str]) -> None:
    """Run a typer app in this process; fail the test unless it exits 0."""
    with pytest.raises(SystemExit) as exit_info:
        run_app(app, argv)
    assert exit_info.value.code in (0, None), f"{argv} exited {exit_info.value.code}"


@pytest.fixture
def run_cli(capsys):
    """``run_cli(app, argv) -> (exit code, stdout, stderr)`` of a typer app run in this process."""

    def run(app, argv: list[str]) -> tuple[int, str, str]:
        capsys.readouterr()
        with pytest.raises(SystemExit) as exit_info:
            run_app(app, [str(a) for a in argv])
        out = capsys.readouterr()
        code = exit_info.value.code
        return (0 if code is None else int(code)), out.out, out.err

    return run


@pytest.fixture(scope="session")
def smoke_dataset(tmp_path_factory) -> Path:
    """``datagen dataset --config configs/smoke.yaml``: 12 images of 256 px (7 train, 2 val, 3 test)."""
    from datagen.cli import app

    root = tmp_path_factory.mktemp("smoke-dataset")
    old = os.environ.get("STELLA_CACHE_DIR")
    os.environ["STELLA_CACHE_DIR"] = str(root / "cache")
    try:
        run_ok(app, ["dataset", "--config", str(CONFIGS / "smoke.yaml"), "--out", str(root / "data")])
    finally:
        if old is None:
            os.environ.pop("STELLA_CACHE_DIR", None)
        else:
            os.environ["STELLA_CACHE_DIR"] = old
    return root / "data"


@pytest.fixture(scope="session")
def smoke_run(smoke_dataset, tmp_path_factory) -> Path:
    """``train cda`` on the smoke dataset with the smoke config (1 epoch): the run folder."""
    from training.cli import app

    out = tmp_path_factory.mktemp("smoke-run") / "run"
    run_ok(app, ["cda", "--dataset", str(smoke_dataset), "--config", str(SMOKE_TRAIN_CONFIG), "--out", str(out),
                 "--no-progress"])
    return out
