"""``datagen dataset``: poses, catalogue, images and ground truth in one dataset folder.

The folder (docs/conventions.md): ``camera.json, poses.parquet, images/, gt_ellipses.parquet,
annotations.json, split.json, manifest.json`` and ``catalogue.parquet`` (a copy, or its path in
the manifest when it is large). Configs (``configs/``):

* ``cresent_plus.yaml``: CRESENT+-like random poses (STELLA paper, section "CRESENT+"): 100 km,
  off-nadir 20-65 deg in 5 deg steps, random locations, well-lit Sun, 60/20/20 split, 9,595
  images at 1024 x 1024 (``--limit`` for fewer);
* ``cresent365_dataset.yaml``: the orbit poses of ``datagen orbit --config cresent365.yaml``
  (the orbit config itself is also accepted: ``--config configs/cresent365.yaml``);
* ``smoke.yaml``: a dozen 256 x 256 images over a small synthetic region, in well under a minute.

When ``catalogue.path`` is null the embedded synthetic world is used
(:func:`catalogue_tools.build.synthetic_catalogue_path`, cached). Every step is resumable:
poses are regenerated deterministically from the seed, an existing image is kept only when it was
drawn from the same pose, camera, catalogue and render settings and is a whole PNG (else redrawn;
``--force`` redraws all), images of poses no longer in the set are removed, and the ground truth
is rewritten.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Sequence

import numpy as np
import pyarrow as pa

from catalogue_tools.build import SyntheticWorldConfig, synthetic_catalogue_path
from datagen.config import CameraConfig, load_orbit_config
from datagen.masks import MaskConfig, occlusion_terrain, read_catalogue_craters, write_ground_truth
from datagen.orbit import run_orbit
from datagen.random_poses import RandomPoseConfig, sample_random_poses
from datagen.render import MOON_RENDER_SETTINGS, RenderConfig, render_poses
from stella.config import bounded, from_mapping, load_config, merge, parse_overrides, read_yaml_file, to_mapping
from stella.errors import ConfigError, InputError
from stella.geometry import Camera
from stella.io import atomic_write_bytes, atomic_write_json, atomic_write_table, build_manifest, check_writable, read_json
from stella.io.readers import poses_from_table, read_camera, read_poses

#: Catalogues larger than this are referenced by path in the manifest instead of copied.
COPY_CATALOGUE_MAX_BYTES = 200 * 1024 * 1024


@dataclass(frozen=True)
class PoseSource:
    """Where poses come from: ``random`` (CRESENT+-like sampler) or ``orbit`` (``datagen orbit``)."""

    source: Literal["random", "orbit"] = "random"
    count: int = bounded(12, ge=0)
    random: RandomPoseConfig = field(default_factory=RandomPoseConfig)
    #: A ``datagen orbit`` YAML (relative paths: from this config's folder).
    orbit_config: str | None = None

    def validate(self) -> None:
        if self.source == "orbit" and not self.orbit_config:
            raise ConfigError("field 'poses.orbit_config', value None: source 'orbit' needs a datagen orbit config")
        self.random.validate()


@dataclass(frozen=True)
class CatalogueSource:
    """A ``catalogue.parquet`` (relative paths: from this config's folder), or null: the synthetic world."""

    path: str | None = None
    dem: str | None = None
    synthetic: SyntheticWorldConfig = field(default_factory=SyntheticWorldConfig)


@dataclass(frozen=True)
class SplitConfig:
    """Fractions of images in train / val / test (a seeded random permutation)."""

    train: float = bounded(0.6, ge=0, le=1)
    val: float = bounded(0.2, ge=0, le=1)
    test: float = bounded(0.2, ge=0, le=1)

    def validate(self) -> None:
        parts = (self.train, self.val, self.test)
        if abs(sum(parts) - 1.0) > 1e-9:
            raise ConfigError(f"field 'split', value {list(parts)!r}: fractions must be >= 0 and sum to 1")


@dataclass(frozen=True)
class DatasetConfig:
    """The ``datagen dataset`` config (module docstring)."""

    name: str = "dataset"
    seed: int = bounded(0, ge=0)
    #: Use only the first ``limit`` poses (None: all).
    limit: int | None = bounded(None, ge=0)
    #: Intrinsics of random-pose datasets (their off-nadir angles come from ``poses.random``;
    #: orbit datasets take the orbit config's camera).
    camera: CameraConfig = field(default_factory=CameraConfig)
    poses: PoseSource = field(default_factory=PoseSource)
    catalogue: CatalogueSource = field(default_factory=CatalogueSource)
    render: RenderConfig = field(default_factory=RenderConfig)
    masks: MaskConfig = field(default_factory=MaskConfig)
    split: SplitConfig = field(default_factory=SplitConfig)

    def validate(self) -> None:
        for part in (self.camera, self.poses, self.render, self.masks, self.split):
            part.validate()


def _resolve(path: str | None, base: Path | None) -> str | None:
    if path is None:
        return None
    p = Path(path).expanduser()
    if not p.is_absolute() and base is not None:
        p = base / p
    return str(p.resolve())


def world_overrides(world: str) -> list[str]:
    """``--set`` values that render and label a dataset config in ``world`` (docs/world.md).

    Parameters
    ----------
    world : str
        ``legacy`` (the config as it is: nothing to set) or ``moon`` (the moon world's render
        settings, :data:`datagen.render.MOON_RENDER_SETTINGS`, and its labels, ``masks.world``).

    Returns
    -------
    overrides : list of str
        ``dotted.key=value`` strings for :func:`load_dataset_config`.
    """
    if world == "legacy":
        return []
    if world != "moon":
        raise ConfigError(f"field 'world', value {world!r}: must be legacy or moon")
    return [f"render.{key}={value}" for key, value in MOON_RENDER_SETTINGS.items()] + ["masks.world=moon"]


def load_dataset_config(path: str | Path | None, overrides: Sequence[str] = ()) -> DatasetConfig:
    """Load a dataset config; a ``datagen orbit`` config (top-level ``orbit`` and ``schedule``) is
    accepted too and becomes an orbit dataset with every image in the test split.

    Relative ``poses.orbit_config``, ``catalogue.path`` and ``catalogue.dem`` are resolved against
    the config file's folder.

    Parameters
    ----------
    path : str or pathlib.Path or None
        The YAML config; None: the defaults.
    overrides : sequence of str
        ``--set key=value`` overrides applied on top of the file.

    Returns
    -------
    config : DatasetConfig
        The resolved config, its paths absolute.
    """
    base = Path(path).resolve().parent if path is not None else None
    if path is not None and Path(path).is_file():
        raw = read_yaml_file(path) or {}
        if isinstance(raw, dict) and "orbit" in raw and "schedule" in raw:
            data = {"name": Path(path).stem, "poses": {"source": "orbit", "orbit_config": str(Path(path).resolve())},
                    "split": {"train": 0.0, "val": 0.0, "test": 1.0}}
            data = merge(data, parse_overrides(overrides)) if overrides else data
            return from_mapping(DatasetConfig, data, source=str(path))
    try:
        config = load_config(DatasetConfig, path, overrides)
    except ConfigError as exc:
        message = str(exc)
        if message.startswith("field '") and path is not None:
            raise ConfigError(f"{path}: {message}") from None
        raise
    poses = dataclasses.replace(config.poses, orbit_config=_resolve(config.poses.orbit_config, base))
    catalogue = dataclasses.replace(config.catalogue, path=_resolve(config.catalogue.path, base),
                                    dem=_resolve(config.catalogue.dem, base))
    return dataclasses.replace(config, poses=poses, catalogue=catalogue)


def make_split(image_ids: np.ndarray, config: SplitConfig, seed: int) -> dict[str, list[int]]:
    """Seeded random split of ``image_ids`` into train / val / test (sorted lists).

    Parameters
    ----------
    image_ids : numpy.ndarray of int, shape (N,)
        The images to split.
    config : SplitConfig
        Fractions of train, val and test.
    seed : int
        Seeds the permutation.

    Returns
    -------
    split : dict of str to list of int
        ``train``, ``val``, ``test`` -> sorted image ids.
    """
    ids = np.asarray(image_ids, dtype=np.int64)
    order = np.random.default_rng([int(seed), 0x5B117]).permutation(ids.size)
    n_train = int(round(config.train * ids.size))
    n_val = int(round(config.val * ids.size))
    parts = {"train": order[:n_train], "val": order[n_train:n_train + n_val], "test": order[n_train + n_val:]}
    return {name: sorted(int(i) for i in ids[rows]) for name, rows in parts.items()}


def orbit_poses(config: DatasetConfig, out: Path, progress: bool) -> tuple[pa.Table, Camera, dict[str, Any]]:
    """The poses and camera of an orbit dataset: `datagen orbit` run once into `out/orbit` (reused).

    Parameters
    ----------
    config : DatasetConfig
        Dataset config with ``poses.source == "orbit"`` and ``poses.orbit_config`` set.
    out : pathlib.Path
        The dataset folder; the orbit run goes to ``out / "orbit"``.
    progress : bool
        Show progress bars.

    Returns
    -------
    table : pyarrow.Table
        The ``poses.parquet`` table (camera centres m, ``MOON_FIXED``).
    camera : Camera
        The orbit config's intrinsics.
    info : dict of str to Any
        ``orbit_config`` and ``orbit_folder`` paths, for the manifest.
    """

    orbit_path = Path(config.poses.orbit_config)
    orbit_config = load_orbit_config(orbit_path)
    orbit_dir = out / "orbit"
    if not _orbit_folder_matches(orbit_dir, orbit_config):  # absent, or made from another orbit config
        run_orbit(orbit_config, orbit_dir, config_path=orbit_path, progress=progress)
    poses = read_poses(orbit_dir / "poses.parquet")
    camera = read_camera(orbit_dir / "camera.json")
    return poses.table, camera, {"orbit_config": str(orbit_path), "orbit_folder": str(orbit_dir)}


def _orbit_folder_matches(orbit_dir: Path, orbit_config: Any) -> bool:
    """Whether ``orbit_dir`` holds a complete ``datagen orbit`` run of exactly ``orbit_config``."""
    manifest_path = orbit_dir / "manifest.json"
    if not manifest_path.is_file():
        return False
    try:
        recorded = read_json(manifest_path).get("config")
    except (InputError, AttributeError):
        return False
    return recorded == json.loads(json.dumps(to_mapping(orbit_config)))


def remove_stale_images(images_dir: Path, image_ids: np.ndarray) -> list[Path]:
    """Delete ``images/NNNNNN.png`` files whose id is not a pose of the dataset (left by an earlier run).

    Parameters
    ----------
    images_dir : pathlib.Path
        The dataset's ``images`` folder (may be absent).
    image_ids : numpy.ndarray of int, shape (N,)
        Image ids of the dataset's poses.

    Returns
    -------
    removed : list of pathlib.Path
        The files deleted.
    """
    keep = {f"{int(i):06d}.png" for i in image_ids}
    removed = []
    if images_dir.is_dir():
        for path in sorted(images_dir.glob("*.png")):
            if path.stem.isdigit() and path.name not in keep:
                path.unlink()
                removed.append(path)
    return removed


def build_dataset(config: DatasetConfig, out_dir: str | Path, workers: int = 1, force: bool = False,
                  use_ray: bool = False, progress: bool = True, config_path: str | Path | None = None,
                  executor: str = "process", ray_address: str | None = None, render: bool = True,
                  device: str = "cpu") -> dict[str, Any]:
    """Write the dataset folder of ``config`` to ``out_dir`` (docs/conventions.md) and its ``manifest.json``.

    Parameters
    ----------
    config : DatasetConfig
        The resolved dataset config.
    out_dir : str or pathlib.Path
        The dataset folder.
    workers : int
        Worker processes for rendering and masks (:func:`stella.io.runner.run_items`).
    force : bool
        Redraw images that already exist.
    use_ray : bool
        Same as ``executor="ray"``.
    progress : bool
        Show progress bars.
    config_path : str or pathlib.Path or None
        The YAML file, hashed into the manifest.
    executor : str
        ``"process"`` or ``"ray"`` (:func:`stella.io.runner.run_items`).
    ray_address : str or None
        Address of a running Ray cluster, for ``executor="ray"``.
    render : bool
        False writes poses, camera, catalogue and ground truth only (no images), for the
        geometry-only evaluation; set ``masks.coco_masks: false`` as well to skip the COCO masks.
    device : str
        Where the renderer marches its rays (:func:`datagen.render.render_poses`).

    Returns
    -------
    manifest : dict of str to Any
        The manifest written to ``out_dir/manifest.json``.
    """
    if use_ray:
        executor = "ray"
    started = time.perf_counter()
    out = Path(out_dir)
    check_writable(out, "--out", kind="dir")
    if config.catalogue.dem is not None and not Path(config.catalogue.dem).is_file():
        raise InputError(f"{config.catalogue.dem}: DEM file not found (config field 'catalogue.dem')")
    timings: dict[str, float] = {}

    # Catalogue: checked where the user keeps it (errors name that file), then copied.
    t0 = time.perf_counter()
    if config.catalogue.path is not None:
        catalogue_path = Path(config.catalogue.path)
        if not catalogue_path.is_file():
            raise InputError(f"{catalogue_path}: catalogue file not found (config field 'catalogue.path')")
        catalogue_origin = str(catalogue_path)
    else:
        catalogue_path = synthetic_catalogue_path(config.catalogue.synthetic, progress=progress,
                                                  world=config.masks.world)
        catalogue_origin = f"synthetic world {to_mapping(config.catalogue.synthetic)} (cached at {catalogue_path})"
    catalogue, _ = read_catalogue_craters(catalogue_path)
    out.mkdir(parents=True, exist_ok=True)
    if catalogue_path.stat().st_size <= COPY_CATALOGUE_MAX_BYTES:
        local = out / "catalogue.parquet"
        if catalogue_path.resolve() != local.resolve():
            atomic_write_bytes(local, catalogue_path.read_bytes())
            meta = catalogue_path.with_name(catalogue_path.stem + ".meta.json")
            if meta.is_file():
                atomic_write_bytes(out / "catalogue.meta.json", meta.read_bytes())
        catalogue_used = local
    else:
        catalogue_used = catalogue_path
    timings["catalogue_s"] = time.perf_counter() - t0

    # Poses and camera.
    t0 = time.perf_counter()
    pose_info: dict[str, Any] = {"source": config.poses.source}
    if config.poses.source == "orbit":
        table, camera, extra = orbit_poses(config, out, progress)
        pose_info.update(extra)
    else:
        count = config.poses.count if config.limit is None else min(config.poses.count, config.limit)
        table = sample_random_poses(config.poses.random, count, np.random.default_rng([int(config.seed), 0xA11CE]))
        camera = Camera.from_fov(config.camera.width_px, config.camera.height_px, config.camera.fov_deg)
    if config.limit is not None and table.num_rows > config.limit:
        table = table.slice(0, config.limit)
    poses = poses_from_table(table, source="poses")
    atomic_write_table(out / "poses.parquet", table)
    atomic_write_json(out / "camera.json", camera.to_dict())
    timings["poses_s"] = time.perf_counter() - t0

    # Images: drop those of poses this run does not have, redraw those made from other inputs.
    stale: list = []
    render_result = None
    if render:
        stale = remove_stale_images(out / "images", poses.image_id)
        render_result = render_poses(poses, camera, str(catalogue_used), str(out), config.render, force=force,
                                     workers=workers, executor=executor, ray_address=ray_address,
                                     dem=config.catalogue.dem, progress=progress, device=device)
        timings["render_s"] = render_result.wall_s

    # Ground truth (the images just written are checked like external ones).
    t0 = time.perf_counter()
    in_process = workers == 1 and executor == "process"
    terrain = occlusion_terrain(config.masks, catalogue_used, config.catalogue.dem) if in_process else None
    masks = write_ground_truth(out, poses, camera, catalogue, config.masks, terrain=terrain,
                               images_dir=out / "images" if render else None, progress=progress, workers=workers,
                               executor=executor,
                               ray_address=ray_address, catalogue_path=catalogue_used, dem=config.catalogue.dem)
    timings["masks_s"] = time.perf_counter() - t0

    kept_ids = np.array(sorted(set(poses.image_id.tolist()) - set(masks.skipped_images)), dtype=np.int64)
    split = make_split(kept_ids, config.split, config.seed)
    atomic_write_json(out / "split.json", split)
    timings["total_s"] = time.perf_counter() - started
    manifest = build_manifest(
        "datagen dataset", config=to_mapping(config), seeds={"dataset": config.seed, "render": config.render.seed},
        inputs={"config": config_path} if config_path is not None else None,
        counts={"images": len(poses), "rendered": render_result.rendered if render_result else 0,
                "kept_existing_images": render_result.skipped_existing if render_result else 0,
                "render_failed": len(render_result.failed) if render_result else 0,
                "redrawn_existing_images": len(render_result.redrawn) if render_result else 0,
                "removed_stale_images": len(stale),
                "annotated_images": masks.n_images, "annotations": masks.n_annotations,
                "split": {k: len(v) for k, v in split.items()}},
        catalogue={"origin": catalogue_origin, "path": str(catalogue_used), "craters": len(catalogue)},
        poses=pose_info, camera=camera.to_dict(), ground_truth_rejections=masks.rejected,
        skipped_images={str(k): v for k, v in masks.skipped_images.items()},
        render_seconds_per_image=render_result.seconds_per_image if render_result else None, timings_s=timings,
        frames={"poses": "MOON_FIXED", "camera": "OpenCV: +z boresight, +x right, +y down"},
    )
    atomic_write_json(out / "manifest.json", manifest)
    return manifest
