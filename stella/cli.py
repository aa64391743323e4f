"""``stella``: the navigation pipeline and its evaluator."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import numpy as np
import typer

from stella import cli_locate
from stella.cli_options import (
    checkpoint_option,
    config_option,
    dataset_option,
    deprecated_option,
    device_option,
    executor_option,
    out_option,
    progress_option,
    ray_address_option,
    set_option,
    warn_deprecated,
    workers_option,
)
from stella.cli_support import check_run_options, detect_inputs, make_main
from stella.config import load_config
from stella.errors import InputError
from stella.io import check_output_outside_inputs, check_writable, read_json
from stella.io.dataset import Dataset
from stella.io.spice import moon_fixed_frame_problem
from stella.od import tables as od_tables  # a module, so that tests can stand in for run_od_files
from stella.od.api import ODConfig

#: The tiling defaults (training/tiles.py), repeated here so that --help does not import torch
#: (tests/training/test_tiles.py checks that they agree).
DEFAULT_TILE_PX, DEFAULT_OVERLAP_PX = 1024, 128
PYRAMID_HANDOFF_PX = 8.0 * float(np.sqrt(2.0))


def parse_level_thresholds(text: str | None, pyramid: int | None, threshold: float | None) -> tuple[float, ...]:
    """``--level-thresholds``: comma-separated thresholds in [0, 1], one per pyramid level, finest first.

    Parameters
    ----------
    text : str or None
        The flag's value (None: not given).
    pyramid : int or None
        ``--pyramid`` (None: not given; the thresholds then set it).
    threshold : float or None
        ``--threshold``, which the thresholds' first value replaces (so not both).

    Returns
    -------
    tuple of float
        The thresholds (empty when ``text`` is None).

    Raises
    ------
    stella.errors.InputError
        For a value that is not a number in [0, 1], a count other than ``--pyramid``, or ``--threshold`` too.
    """
    if text is None:
        return ()
    values = []
    for part in text.split(","):
        try:
            value = float(part)
        except ValueError:
            raise InputError(f"--level-thresholds, {text!r}: {part.strip()!r} is not a number") from None
        if not (np.isfinite(value) and 0.0 <= value <= 1.0):
            raise InputError(f"--level-thresholds, {text!r}: {part.strip()} must lie in [0, 1]")
        values.append(value)
    if pyramid is not None and len(values) != pyramid:
        raise InputError(f"--level-thresholds, {text!r}: {len(values)} thresholds for --pyramid {pyramid} "
                         "(give one per level)")
    if threshold is not None:
        raise InputError(f"--threshold, {threshold!r}: give it or --level-thresholds (whose first value is the "
                         "finest level's threshold), not both")
    return tuple(values)

app = typer.Typer(help="Crater-based navigation: identify craters, estimate poses, determine the orbit, evaluate.",
                  no_args_is_help=True, add_completion=False)


@app.callback()
def _group() -> None:
    """STELLA pipeline tools."""


@app.command("od")
def od_command(
    estimates: str = typer.Option(..., "--estimates", help="estimates.parquet of `stella locate` (the fixes)."),
    epochs: str = typer.Option(..., "--epochs", help="Any table with image_id and et_s (e.g. poses.parquet); "
                                                   "other columns are ignored."),
    out: Optional[str] = out_option("file", "the OD table, default od.parquet (methods od and core-od-gated); a "
                                    ".json sidecar with the orbit and manifest goes next to it", required=False),
    method: str = typer.Option("core-6", "--method", help="Which estimates method supplies the fixes."),
    config: Optional[str] = config_option("ODConfig fields"),
    overrides: List[str] = set_option(),
    window_days: float = typer.Option(None, "--window-days", help="Fit one arc per window of this many days."),
    propagator: str = typer.Option(None, "--propagator", help="two-body (default) or j2."),
    loss: str = typer.Option(None, "--loss", help="tukey (default), huber, or mean-distance (the paper's L-BFGS-B)."),
    gate_k: float = typer.Option(None, "--gate-k", help="Keep a core fix within this many sigma of the OD."),
    meta_kernel: str = typer.Option(None, "--meta-kernel", help="SPICE meta-kernel replacing the embedded default."),
    moon_frame: str = typer.Option("IAU_MOON", "--moon-frame", help="MOON_FIXED frame of the fixes (IAU_MOON, MOON_ME)."),
) -> None:
    """Orbit determination from the per-image fixes (STELLA-OD), propagated to every epoch."""
    out = "od.parquet" if out is None else out
    problem = moon_fixed_frame_problem(moon_frame)
    if problem:
        raise InputError(f"--moon-frame, {moon_frame!r}: {problem}")
    if meta_kernel is not None and not Path(meta_kernel).is_file():
        raise InputError(f"--meta-kernel, {meta_kernel!r}: meta-kernel file not found")
    check_writable(out, "--out")

    flags = [f"window_days={window_days}"] if window_days is not None else []
    flags += [f"propagator={propagator}"] if propagator is not None else []
    flags += [f"fit.loss={loss}"] if loss is not None else []
    flags += [f"gate_k={gate_k}"] if gate_k is not None else []
    od_config = load_config(ODConfig, config, list(overrides or []) + flags)
    result, table_path, sidecar = od_tables.run_od_files(estimates, epochs, out, method=method, config=od_config,
                                               meta_kernel=meta_kernel, moon_frame=moon_frame)
    typer.echo(f"od: {result.et_s.size} epochs from {result.fix_residual_m.size} fixes "
               f"({int(result.fix_is_outlier.sum())} outliers, {int(result.fix_gate_keep.sum())} kept by the gate), "
               f"median sigma {float(np.nanmedian(result.sigma_pos_m)):.2f} m, {result.message}, "
               f"{result.runtime_s:.2f} s -> {table_path}, {sidecar}")
    if not result:
        typer.echo(f"error: {estimates}: method '{method}': the orbit fit did not converge ({result.message}); "
                   f"{table_path} and {sidecar} hold the last iterate for inspection", err=True)
        raise typer.Exit(code=1)


@app.command("detect")
def detect_command(
    checkpoint: Path = checkpoint_option("e.g. checkpoints/cda_cpu_moon.pt"),
    dataset: Optional[Path] = dataset_option("its images/", required=False),
    images: Optional[Path] = typer.Option(None, "--images", help="Any folder of JPEG, 8/16-bit PNG or TIFF images, "
                                          "grey or colour, of any size (id = numeric file name, else sorted position); "
                                          "run in overlapping tiles."),
    out: Path = out_option("file", "detections.parquet to write (manifest beside it)"),
    split: Optional[str] = typer.Option(None, "--split", help="With --dataset: only this split (train/val/test)."),
    threshold: Optional[float] = typer.Option(None, "--threshold", help="Confidence threshold (default: the "
                                                                         "checkpoint's best-F1 threshold)."),
    tile: Optional[int] = typer.Option(None, "--tile", help=f"Tile side, px (default {DEFAULT_TILE_PX}; with "
                                       "--images, or to tile a dataset's images)."),
    overlap: Optional[int] = typer.Option(None, "--overlap", help=f"Overlap of neighbouring tiles, px (default "
                                          f"{DEFAULT_OVERLAP_PX}): craters narrower than this are seen whole."),
    scale: Optional[float] = typer.Option(None, "--scale", help="Resample each image by this factor before "
                                          "detection (ellipses are mapped back), for imagery far finer or coarser "
                                          "than the training renders (default 1)."),
    pyramid: Optional[int] = typer.Option(None, "--pyramid", help="Image-pyramid levels: detect also at 1/2, 1/4, ... "
                                          "of --scale, each level keeping the craters of its own size window, so "
                                          "that craters wider than ~11 px semi-major axis are found (default 1)."),
    level_thresholds: Optional[str] = typer.Option(None, "--level-thresholds", help="One confidence threshold per "
                                                   "pyramid level, finest first, comma-separated (e.g. "
                                                   "0.65,0.85,0.85,0.92; sets --pyramid to their number; the first "
                                                   "replaces --threshold)."),
    handoff: Optional[float] = typer.Option(None, "--handoff", help=f"Semi-major axis, px at a pyramid level, from "
                                            f"which a crater is left to the next coarser level (default "
                                            f"{PYRAMID_HANDOFF_PX:.1f})."),
    device: str = device_option(),
    workers: int = workers_option(),
    executor: str = executor_option(),
    ray_address: Optional[str] = ray_address_option(),
    progress: bool = progress_option(),
) -> None:
    """Crater detection: masks of a checkpoint's Mask R-CNN -> ellipses (detections.parquet)."""
    # heavy (torch), and needed by this command alone: imported when it runs
    from stella.detect import dataset_image_size, detect_images, images_of_dataset, images_of_folder, sun_in_images
    from training.tiles import TileSettings

    if (dataset is None) == (images is None):
        raise InputError("--dataset / --images: give exactly one of them")
    if split is not None and images is not None:
        raise InputError(f"--split, {split!r}: works with --dataset only (--images takes every image of the folder)")
    check_writable(out, "--out", "file")
    inputs = {"--checkpoint": checkpoint, "--images": images, **detect_inputs(dataset, split)}
    check_output_outside_inputs(out, inputs, "--out", "file")
    check_output_outside_inputs(out.with_name(out.stem + ".manifest.json"), inputs, "--out (its manifest)", "file")
    check_run_options(workers, executor, device)
    if threshold is not None and not 0.0 <= threshold <= 1.0:
        raise InputError(f"--threshold, {threshold!r}: must lie in [0, 1]")
    per_level = parse_level_thresholds(level_thresholds, pyramid, threshold)
    if per_level and pyramid is None:
        pyramid = len(per_level)
    tiling = None
    if images is not None or (tile, overlap, scale, pyramid, handoff) != (None,) * 5:
        tiling = TileSettings(DEFAULT_TILE_PX if tile is None else tile,
                              DEFAULT_OVERLAP_PX if overlap is None else overlap, 1.0 if scale is None else scale,
                              1 if pyramid is None else pyramid, per_level,
                              PYRAMID_HANDOFF_PX if handoff is None else handoff)
        if tiling.problem():
            raise InputError(tiling.problem())
    sun, size, notes = None, None, []  # notes: printed once every input has passed its checks
    if dataset is not None:
        folder = Dataset(dataset)
        items, source, sun = images_of_dataset(folder, split), str(dataset), sun_in_images(folder.poses)
        size = dataset_image_size(folder)
    else:
        items, source = images_of_folder(images, warn=notes.append), str(images)
    result = detect_images(checkpoint, items, out, threshold=threshold, device=device, workers=workers,
                           executor=executor, ray_address=ray_address, progress=progress, source=source, sun=sun,
                           image_size=size, notes=notes, warn=lambda line: typer.echo(line, err=True), tiling=tiling)
    typer.echo(f"detect: {result.n_detections} craters in {result.n_images} images "
               f"({result.n_detections / max(result.n_images, 1):.1f} per image) at threshold {result.threshold:.2f}, "
               f"{result.seconds_per_image:.2f} s per image -> {result.out}")


@app.command("evaluate")
def evaluate_command(
    checkpoint: Optional[str] = checkpoint_option("e.g. checkpoints/cda_cpu_moon.pt, or 'simulated' (the paper's "
                                                  "geometry-only setting: no images, noisy ground truth)",
                                                  required=False),
    out: Path = out_option("folder", "the run: every stage's output, report.md, report.html"),
    dataset: Optional[Path] = dataset_option("from datagen dataset", required=False),
    orbit_days: Optional[float] = typer.Option(None, "--orbit-days", help="Instead of --dataset: the first N days "
                                               "of the CRESENT-365 orbit, built in OUT/dataset (rendered for a "
                                               "checkpoint, ground truth only for 'simulated')."),
    config: Optional[Path] = config_option("EvaluateConfig fields (configs/evaluate.yaml)"),
    overrides: List[str] = set_option(),
    catalogue: Optional[Path] = typer.Option(None, "--catalogue", help="Catalogue (default: the dataset's)."),
    workers: int = workers_option(),
    executor: str = executor_option(),
    ray_address: Optional[str] = ray_address_option(),
    device: str = device_option("detection, and rendering with --orbit-days"),
    progress: bool = progress_option(),
    prior: Optional[str] = typer.Option(None, "--prior", help="Prior poses: fixed (the paper's: the true pose "
                                        "perturbed within 11 km / 0.02 deg) or sequential (images in time order, "
                                        "each position predicted by STELLA-OD from the earlier fixes); overrides "
                                        "the config's 'prior' (default fixed)."),
    detector: Optional[str] = deprecated_option("--detector"),
) -> None:
    """A detector judged end to end: detect -> priors -> locate -> OD -> metrics -> report."""
    # heavy (torch, matplotlib), and needed by this command alone: imported when it runs
    from stella.evaluate import evaluate, load_evaluate_config
    from stella.report import format_pose_table
    from training.evaluation import format_table3

    if detector is not None:
        warn_deprecated("--detector")
        if checkpoint is not None and checkpoint != detector:
            raise InputError(f"--detector, {detector!r}: --checkpoint {checkpoint!r} is given too; give one")
        checkpoint = detector
    if checkpoint is None:
        raise InputError("--checkpoint: missing (a train cda checkpoint, or 'simulated')")
    detector = checkpoint
    check_writable(out, "--out", "dir")
    check_run_options(workers, executor, device)  # before any stage, as every other check
    if prior is not None and prior not in ("fixed", "sequential"):
        raise InputError(f"--prior, {prior!r}: must be fixed or sequential")
    resolved = load_evaluate_config(config, list(overrides or ()) + ([f"prior={prior}"] if prior else []))
    result = evaluate(out, detector, resolved, dataset_dir=dataset, orbit_days=orbit_days, catalogue=catalogue,
                      workers=workers, executor=executor, ray_address=ray_address, device=device,
                      progress=progress, echo=typer.echo)
    cda = result.run_dir / "cda_metrics.json"
    if detector != "simulated" and cda.is_file():
        typer.echo(format_table3(read_json(cda)))
    typer.echo(format_pose_table(result.metrics))
    typer.echo(f"report: {result.report_html} (and {result.report_md.name}); stages run: "
               f"{', '.join(result.stages_run) or 'none (all up to date)'}")


cli_locate.register(app)  # locate, simulate-detections, metrics, make-priors (after od, detect, evaluate in --help)

main = make_main(app)
