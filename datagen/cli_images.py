"""The image commands of ``datagen``: ``render``, ``masks``, ``dataset``, ``preview``.

``register(app)`` adds them to the ``datagen`` typer app (``datagen/cli.py``). Commands only
wire arguments to the library functions of :mod:`datagen.render`, :mod:`datagen.masks`,
:mod:`datagen.dataset` and :mod:`datagen.preview`; errors are :class:`stella.errors.StellaError`
and print as one line.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import List, Optional

import typer

from stella.config import load_config
from stella.io import check_writable


def render_command(
    poses: Path = typer.Option(..., "--poses", help="poses.parquet (camera.json beside it, or --camera)."),
    catalogue: Optional[Path] = typer.Option(None, "--catalogue", help="catalogue.parquet whose terrain is drawn "
                                             "(default: the bare sphere)."),
    out: Path = typer.Option(..., "--out", help="Output folder; images go to OUT/images/{image_id:06d}.png."),
    camera: Optional[Path] = typer.Option(None, "--camera", help="camera.json (default: beside poses.parquet)."),
    config: Optional[Path] = typer.Option(None, "--config", help="YAML with the render settings (RenderConfig)."),
    overrides: List[str] = typer.Option([], "--set", help="Override a render setting, e.g. --set bit_depth=16."),
    dem: Optional[Path] = typer.Option(None, "--dem", help="Base DEM instead of the catalogue's own."),
    force: bool = typer.Option(False, "--force", help="Redraw images that already exist."),
    workers: int = typer.Option(1, "--workers", min=1, help="Worker processes on this machine."),
    ray: bool = typer.Option(False, "--ray", help="Same as --executor ray."),
    executor: str = typer.Option("process", "--executor", help="process (a local process pool) or ray "
                                 "(pip install '.\\[cluster]')."),
    ray_address: Optional[str] = typer.Option(None, "--ray-address", help="Ray cluster to join "
                                              "(default $RAY_ADDRESS, else a local Ray)."),
    limit: Optional[int] = typer.Option(None, "--limit", min=0, help="Render only the first N poses."),
    device: str = typer.Option("cpu", "--device", help="Where the rays are marched: cpu, cuda or cuda:N."),
) -> None:
    """Render every pose (resumable: an existing image is kept only if it was drawn from the same inputs)."""
    from datagen.render import RenderConfig, render_images

    check_writable(out, "--out", kind="dir")
    render_config = load_config(RenderConfig, config, overrides)
    result = render_images(poses, out, render_config, camera_path=camera, catalogue_path=catalogue, dem=dem,
                           limit=limit, force=force, workers=workers, executor="ray" if ray else executor,
                           ray_address=ray_address, device=device)
    rate = f" ({result.seconds_per_image:.2f} s/image)" if result.rendered else ""
    redrawn = f" ({len(result.redrawn)} existing ones redrawn: {_first_reason(result.redrawn)})" if result.redrawn else ""
    typer.echo(f"rendered {result.rendered} images{rate}{redrawn}, "
               f"kept {result.skipped_existing} existing, {len(result.failed)} failed -> {out / 'images'}")


def _first_reason(redrawn: dict[int, str]) -> str:
    image_id = min(redrawn)
    more = f", and {len(redrawn) - 1} more" if len(redrawn) > 1 else ""
    return f"{image_id:06d}.png {redrawn[image_id]}{more}"


def masks_command(
    dataset: Path = typer.Option(..., "--dataset", help="Dataset folder with poses.parquet and camera.json."),
    catalogue: Path = typer.Option(..., "--catalogue", help="catalogue.parquet to project."),
    config: Optional[Path] = typer.Option(None, "--config", help="YAML with the filter settings (MaskConfig)."),
    overrides: List[str] = typer.Option([], "--set", help="Override a filter, e.g. --set min_b_px=5."),
    images: Optional[Path] = typer.Option(None, "--images", help="Images to check (default DATASET/images; "
                                          "missing or corrupt ones are named and skipped)."),
    dem: Optional[Path] = typer.Option(None, "--dem", help="Base DEM for the line-of-sight test."),
) -> None:
    """Project the catalogue with the true poses: gt_ellipses.parquet and COCO annotations.json."""
    from datagen.masks import MaskConfig, write_masks

    mask_config = load_config(MaskConfig, config, overrides)
    for name in ("gt_ellipses.parquet", "annotations.json", "masks_manifest.json"):
        check_writable(dataset / name, "--dataset")
    result = write_masks(dataset, catalogue, mask_config, images_dir=images, dem=dem,
                         note=lambda line: typer.echo(line, err=True))
    typer.echo(f"{result.n_annotations} craters in {result.n_images} images "
               f"({len(result.skipped_images)} images skipped) -> {dataset / 'gt_ellipses.parquet'}, "
               f"{dataset / 'annotations.json'}")


def dataset_command(
    config: Path = typer.Option(..., "--config", help="Dataset config (configs/smoke.yaml, cresent_plus.yaml, "
                                "cresent365_dataset.yaml) or a datagen orbit config."),
    out: Path = typer.Option(..., "--out", help="Dataset folder to write."),
    overrides: List[str] = typer.Option([], "--set", help="Override a config value, e.g. --set render.bit_depth=16."),
    limit: Optional[int] = typer.Option(None, "--limit", min=0, help="Use only the first N poses."),
    workers: int = typer.Option(1, "--workers", min=1, help="Render worker processes."),
    force: bool = typer.Option(False, "--force", help="Redraw images that already exist."),
    ray: bool = typer.Option(False, "--ray", help="Same as --executor ray."),
    executor: str = typer.Option("process", "--executor", help="process (a local process pool) or ray."),
    ray_address: Optional[str] = typer.Option(None, "--ray-address", help="Ray cluster to join "
                                              "(default $RAY_ADDRESS, else a local Ray)."),
    device: str = typer.Option("cpu", "--device", help="Where the renderer marches its rays: cpu, cuda or cuda:N."),
) -> None:
    """Poses, catalogue, images, ground truth and split.json: the dataset folder of CONVENTIONS.md."""
    import dataclasses

    from datagen.dataset import build_dataset, load_dataset_config

    dataset_config = load_dataset_config(config, overrides)
    if limit is not None:
        dataset_config = dataclasses.replace(dataset_config, limit=limit)
    started = time.perf_counter()
    manifest = build_dataset(dataset_config, out, workers=workers, force=force, config_path=config,
                             executor="ray" if ray else executor, ray_address=ray_address, device=device)
    counts = manifest["counts"]
    typer.echo(f"dataset {out}: {counts['images']} images ({counts['rendered']} rendered, "
               f"{counts['redrawn_existing_images']} of them replacing images drawn from other inputs or damaged, "
               f"{manifest['render_seconds_per_image']:.2f} s/image), {counts['annotations']} craters, "
               f"split {counts['split']}, {time.perf_counter() - started:.1f} s")


def preview_command(
    dataset: Path = typer.Argument(..., help="Dataset folder."),
    image_id: int = typer.Option(..., "--image-id", help="Image to draw."),
    out: Optional[Path] = typer.Option(None, "--out", help="PNG to write (default DATASET/previews/preview_ID.png)."),
    scale: float = typer.Option(1.0, "--scale", min=0.05, max=8.0, help="Resize factor."),
) -> None:
    """Write a PNG of an image with its ground-truth ellipses drawn over it."""
    from datagen.preview import write_preview

    path = write_preview(dataset, image_id, out, scale=scale)
    typer.echo(str(path))


def register(app: typer.Typer) -> None:
    """Add ``render``, ``masks``, ``dataset`` and ``preview`` to the ``datagen`` app."""
    app.command("render")(render_command)
    app.command("masks")(masks_command)
    app.command("dataset")(dataset_command)
    app.command("preview")(preview_command)
