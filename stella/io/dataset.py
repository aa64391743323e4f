"""One reader for a dataset folder (CONVENTIONS.md "Files at stage boundaries").

A dataset is one folder: ``camera.json, poses.parquet, images/, gt_ellipses.parquet,
annotations.json, split.json, manifest.json`` (and ``catalogue.parquet`` or its path in the
manifest). ``datagen`` writes it; ``datagen masks``, ``stella simulate-detections``, training,
detection and evaluation read it through :class:`Dataset`, so a bad file gets the same one-line
error whichever command reads it.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

import numpy as np

from stella.errors import InputError
from stella.io import read_json, sha256_file

SPLITS = ("train", "val", "test")


class Dataset:
    """A dataset folder, read lazily: each file is read and validated on first use.

    Parameters
    ----------
    root : the dataset folder (a file inside it is accepted and means its folder).
    """

    def __init__(self, root: str | Path) -> None:
        root = Path(root)
        if root.is_file():
            root = root.parent
        if not root.is_dir():
            raise InputError(f"{root}: dataset folder not found")
        self.root = root

    def __repr__(self) -> str:
        return f"Dataset({str(self.root)!r})"

    # -- paths ----------------------------------------------------------------------------------
    def path(self, name: str) -> Path:
        """Path of a file of the folder (not checked)."""
        return self.root / name

    @property
    def images_dir(self) -> Path:
        return self.root / "images"

    @property
    def annotations_path(self) -> Path:
        return self.root / "annotations.json"

    def image_path(self, image_id: int) -> Path:
        """``images/{image_id:06d}.png`` (CONVENTIONS.md)."""
        return self.images_dir / f"{int(image_id):06d}.png"

    def require(self, name: str) -> Path:
        """Path of a file that must exist, else the one-line error naming it."""
        path = self.root / name
        if not path.exists():
            raise InputError(f"{path}: file not found (the dataset {self.root} has no {name})")
        return path

    # -- contents -------------------------------------------------------------------------------
    @functools.cached_property
    def camera(self):
        """Intrinsics of ``camera.json`` (:class:`stella.geometry.Camera`)."""
        from stella.io.readers import read_camera

        return read_camera(self.require("camera.json"))

    @functools.cached_property
    def poses(self):
        """True poses of ``poses.parquet`` (validated)."""
        from stella.io.readers import read_poses

        return read_poses(self.require("poses.parquet"))

    @property
    def image_ids(self) -> np.ndarray:
        """Every image id of the poses, sorted (int64)."""
        return np.sort(self.poses.image_id)

    @functools.cached_property
    def split(self) -> dict[str, list[int]]:
        """``split.json``: image ids per split; ids must be poses of the dataset."""
        path = self.require("split.json")
        data = read_json(path)
        if not isinstance(data, dict):
            raise InputError(f"{path}: expected an object with keys {', '.join(SPLITS)}")
        known = set(self.poses.image_id.tolist())
        out: dict[str, list[int]] = {}
        for name, ids in data.items():
            if not isinstance(ids, list) or not all(isinstance(i, int) and not isinstance(i, bool) for i in ids):
                raise InputError(f"{path}: field '{name}': expected a list of integer image ids")
            unknown = [i for i in ids if i not in known]
            if unknown:
                raise InputError(f"{path}: field '{name}', value {unknown[0]}: image id has no pose in poses.parquet")
            out[str(name)] = [int(i) for i in ids]
        return out

    def split_ids(self, split: str | None) -> np.ndarray:
        """Image ids of one split (sorted), or of the whole dataset when ``split`` is None or 'all'."""
        if split in (None, "all"):
            return self.image_ids
        if split not in self.split:
            raise InputError(f"{self.root / 'split.json'}: field '{split}': no such split "
                             f"(have {', '.join(sorted(self.split))})")
        return np.sort(np.asarray(self.split[split], dtype=np.int64))

    def gt_ellipses(self):
        """Ground truth: (image_id (M,), crater_id (M,), ellipses (M, 5) ``[x, y, a, b, theta]`` px, rad).

        Every image id must have a pose in ``poses.parquet``.
        """
        from stella.io.readers import read_gt_ellipses

        path = self.require("gt_ellipses.parquet")
        return read_gt_ellipses(path, known_image_ids=self.poses.image_id, poses_source=self.path("poses.parquet"))

    @functools.cached_property
    def annotations(self) -> dict[str, Any]:
        """The COCO ``annotations.json`` (RLE masks), checked for the keys training reads."""
        path = self.require("annotations.json")
        coco = read_json(path)
        for key in ("images", "annotations"):
            if not isinstance(coco, dict) or not isinstance(coco.get(key), list):
                raise InputError(f"{path}: field '{key}': missing or not a list (not a COCO file)")
        return coco

    @functools.cached_property
    def manifest(self) -> dict[str, Any]:
        """``manifest.json`` of the folder ({} when absent)."""
        path = self.root / "manifest.json"
        return read_json(path) if path.is_file() else {}

    def manifest_hash(self) -> str | None:
        """SHA-256 of ``manifest.json`` (what a checkpoint records of its dataset), None when absent."""
        path = self.root / "manifest.json"
        return sha256_file(path) if path.is_file() else None
