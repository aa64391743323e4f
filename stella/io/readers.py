"""Readers of the boundary files (CONVENTIONS.md), one per file.

Every command reads these files through the functions here, so a bad file gets the same
one-line error whichever command reads it.
"""

from __future__ import annotations

from pathlib import Path


def read_camera(path: str | Path):
    """``camera.json`` -> :class:`stella.geometry.Camera`."""
    from datagen.random_poses import read_camera as _read

    return _read(path)


def read_poses(path: str | Path):
    """``poses.parquet`` -> validated pose set."""
    from datagen.random_poses import read_poses as _read

    return _read(path)


def read_gt_ellipses(path: str | Path):
    """``gt_ellipses.parquet`` -> (image_id (M,), crater_id (M,), ellipses (M, 5))."""
    from stella.datasets import read_gt_ellipses as _read

    return _read(path)
