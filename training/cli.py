"""``train``: crater detector training (``train cda``), evaluation (``train evaluate``), calibration
(``train calibrate``), the threshold of another world's renders (``train threshold``), export and adaptation
(``train adapt``)."""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import List, Optional

import typer

from stella.cli_options import (
    checkpoint_option,
    config_option,
    dataset_option,
    device_option,
    executor_option,
    out_option,
    progress_option,
    ray_address_option,
    set_option,
    workers_option,
)
from stella.cli_support import make_main
from stella.errors import InputError
from stella.io import check_output_outside_inputs, check_writable
from stella.io.runner import check_runner_options
from training.adapt import adapt_checkpoint, image_files, load_adapt_config
from training.checkpoint import export_with_card
from training.config import load_train_config
from training.data import dataset_inputs
from training.evaluation import (
    CALIBRATION_MATCH_IOU,
    THRESHOLD_TOLERANCE,
    calibrate_checkpoint,
    evaluate_checkpoint,
    format_table3,
    pick_threshold,
)
from training.train import train_cda

app = typer.Typer(help="Train the crater detection algorithm (Mask R-CNN, MobileNetV2 backbone).",
                  no_args_is_help=True, add_completion=False)


@app.callback()
def _group() -> None:
    """Training tools."""


def _check_run_flags(device: str, threshold: float | None = None, limit: int | None = None,
                     workers: int | None = None, executor: str = "process") -> None:
    """The flags of ``evaluate`` and ``calibrate``, checked before any work: one line naming the flag."""
    if device not in ("cpu", "cuda"):
        raise InputError(f"--device, value {device!r}: expected cpu or cuda")
    if threshold is not None and not (math.isfinite(threshold) and 0.0 <= threshold <= 1.0):
        raise InputError(f"--threshold, value {threshold!r}: must be a confidence in [0, 1]")
    if limit is not None and limit < 1:
        raise InputError(f"--limit, value {limit!r}: must be >= 1 (at most this many images)")
    if workers is not None:
        check_runner_options(workers, executor)
    if device == "cuda":
        import torch  # heavy: only for the CUDA check

        if not torch.cuda.is_available():
            raise InputError("--device, value 'cuda': no CUDA device is available here")


@app.command("cda")
def cda_command(
    dataset: Path = dataset_option("a datagen dataset (images, annotations.json, split.json)"),
    out: Path = out_option("folder", "the run: last.pt, best.pt, history.json, tb/"),
    config: Optional[Path] = config_option("the training settings, e.g. configs/train_cda_cpu.yaml"),
    overrides: List[str] = set_option(),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out from its last.pt."),
    device: str = device_option("where the network trains: cpu or cuda"),
    progress: bool = progress_option(),
) -> None:
    """Train the crater Mask R-CNN; the checkpoint of best validation F1 is best.pt."""
    _check_run_flags(device)
    check_writable(out, "--out", "dir")
    check_output_outside_inputs(out, dataset_inputs(dataset), flag="--out", kind="dir")
    resolved = load_train_config(config, overrides or ())
    result = train_cda(dataset, out, resolved, resume=resume, device=device, progress=progress)
    best = result.best
    if best:
        typer.echo(f"trained {result.epochs_run} epochs in {result.wall_s / 60:.1f} min; best epoch "
                   f"{result.best_epoch + 1}: precision {best['precision']:.3f}, recall {best['recall']:.3f}, "
                   f"F1 {best['f1']:.3f} at threshold {best['threshold']:.2f} -> {out / 'best.pt'}")
    else:
        typer.echo(f"nothing to do: {out / 'last.pt'} has finished all {resolved.epochs} epochs")


@app.command("evaluate")
def evaluate_command(
    checkpoint: Path = checkpoint_option(),
    dataset: Path = dataset_option("images and annotations.json"),
    split: str = typer.Option("test", "--split", help="train, val, test or all."),
    out: Path = out_option("file", "the metrics JSON, default cda_metrics.json (a PR plot goes beside it)",
                           required=False),
    threshold: Optional[float] = typer.Option(None, "--threshold", help="Report at this confidence instead of "
                                                                         "the best-F1 one."),
    limit: Optional[int] = typer.Option(None, "--limit", help="Evaluate at most this many images of the split."),
    device: str = device_option(),
    workers: int = workers_option(),
    executor: str = executor_option(),
    ray_address: Optional[str] = ray_address_option(),
    progress: bool = progress_option(),
) -> None:
    """The paper's Table 3 for a checkpoint on a dataset split, with F1 by solar angle and crater size."""
    out = Path("cda_metrics.json") if out is None else out
    _check_run_flags(device, threshold, limit, workers, executor)
    check_writable(out, "--out", "file")
    inputs = {"--checkpoint": checkpoint, **dataset_inputs(dataset)}
    check_output_outside_inputs(out, inputs, flag="--out")
    check_output_outside_inputs(out.with_suffix(".pr.png"), inputs, flag="--out (its .pr.png plot)")
    report = evaluate_checkpoint(checkpoint, dataset, split=split, out=out, threshold=threshold, limit=limit,
                                 device=device, progress=progress, workers=workers, executor=executor,
                                 ray_address=ray_address)
    typer.echo(format_table3(report))
    typer.echo(f"wrote {out}")


@app.command("calibrate")
def calibrate_command(
    checkpoint: Path = checkpoint_option(),
    dataset: List[Path] = dataset_option("calibration images with annotations.json that the detector was not "
                                         "trained on (repeatable)"),
    out: Path = out_option("file", "the calibrated checkpoint (may be --checkpoint itself)"),
    split: str = typer.Option("val", "--split", help="train, val, test or all."),
    limit: Optional[int] = typer.Option(None, "--limit", help="At most this many images of the split."),
    labels: str = typer.Option("catalogue", "--labels", help="catalogue: true positives of catalogue craters only "
                               "(the craters navigation matches); all: background craters too."),
    match_iou: float = typer.Option(CALIBRATION_MATCH_IOU, "--match-iou",
                                    help="The mask IoU a measured true positive must exceed (below the F1 tables' "
                                         "0.5: that gate keeps only masks over 0.71 of their crater, so the median "
                                         "would understate a shrunk detector's bias)."),
    device: str = device_option(),
    workers: int = workers_option(),
    executor: str = executor_option(),
    ray_address: Optional[str] = ray_address_option(),
    progress: bool = progress_option(),
) -> None:
    """Measure the detector's ellipse bias (median fitted minus true x, y, a, b; by solar angle along and across the
    Sun) and store it in the checkpoint; stella detect subtracts it."""
    _check_run_flags(device, None, limit, workers, executor)
    check_writable(out, "--out", "file")
    inputs: dict[str, Path] = {}
    for k, folder in enumerate(dataset):  # --out may be --checkpoint itself (replaced atomically)
        inputs.update(dataset_inputs(folder, "--dataset" if len(dataset) == 1 else f"--dataset #{k + 1}"))
    check_output_outside_inputs(out, inputs, flag="--out")
    bias = calibrate_checkpoint(checkpoint, dataset, out, split=split, limit=limit, device=device,
                                progress=progress, workers=workers, executor=executor, ray_address=ray_address,
                                labels=labels, match_iou=match_iou)
    of = " of catalogue craters" if labels == "catalogue" else ""
    typer.echo(f"ellipse bias over {bias['true_positives']} true positives{of} (mask IoU > {bias['match_iou']:g}) "
               f"of {bias['images']} images: "
               + ", ".join(f"{k} {bias[k]:+.3f}" for k in ("x_px", "y_px", "a_px", "b_px"))
               + f" px; stella detect subtracts it -> {out}")
    for name, edges_key, line in (
            ("by_solar_angle", "edges_deg",
             lambda t, k, lo, hi: f"  solar angle {lo:g}-{hi:g} deg ({t['true_positives'][k]} true positives): "
                                  f"along-Sun {t['along_sun_px'][k]:+.3f}, across {t['across_sun_px'][k]:+.3f}, "),
            ("by_size", "edges_px",
             lambda t, k, lo, hi: f"  fitted a {lo:g}-{hi:g} px ({t['true_positives'][k]} true positives): "
                                  f"along-Sun {t['along_sun_px'][k]:+.3f}, across {t['across_sun_px'][k]:+.3f} "
                                  f"(x {t['x_px'][k]:+.3f}, y {t['y_px'][k]:+.3f} without a Sun), ")):
        table = bias.get(name)
        if not table:
            continue
        edges = table[edges_key]
        for k, (lo, hi) in enumerate(zip(edges[:-1], edges[1:])):
            if table["true_positives"][k]:
                typer.echo(line(table, k, lo, hi) + f"a {table['a_px'][k]:+.3f}, b {table['b_px'][k]:+.3f} px")


@app.command("threshold")
def threshold_command(
    checkpoint: Path = checkpoint_option(),
    dataset: Path = dataset_option("renders of the world the detector is to run in, with annotations.json, that it "
                                   "was not trained on"),
    out: Path = out_option("file", "the checkpoint with the re-picked threshold (may be --checkpoint itself)"),
    split: str = typer.Option("val", "--split", help="train, val, test or all."),
    limit: Optional[int] = typer.Option(None, "--limit", help="At most this many images of the split."),
    device: str = device_option(),
    workers: int = workers_option(),
    executor: str = executor_option(),
    ray_address: Optional[str] = ray_address_option(),
    progress: bool = progress_option(),
) -> None:
    """Re-pick the confidence threshold by best mask F1 on another dataset's split (train cda's rule), for a detector
    moved to another world; the weights and the ellipse calibration stay."""
    _check_run_flags(device, None, limit, workers, executor)
    check_writable(out, "--out", "file")
    check_output_outside_inputs(out, dataset_inputs(dataset), flag="--out")
    source, bias = pick_threshold(checkpoint, dataset, out, split=split, limit=limit, device=device,
                                  progress=progress, workers=workers, executor=executor, ray_address=ray_address)
    before = "" if source["f1_previous"] is None else f"; F1 {source['f1_previous']:.3f} at {source['previous']:.2f}"
    typer.echo(f"threshold {source['previous']:.2f} -> {source['threshold']:.2f}: best F1 {source['f1']:.3f} "
               f"(P {source['precision']:.3f}, R {source['recall']:.3f}) on {source['images']} images of "
               f"{source['dataset']}, split {source['split']}{before} -> {out}")
    if bias:
        measured = bias.get("threshold")
        if measured is None or abs(float(measured) - source["threshold"]) >= THRESHOLD_TOLERANCE:
            at = "an unknown threshold" if measured is None else f"threshold {float(measured):.2f}"
            typer.echo(f"note: the ellipse calibration was measured at {at}; rerun train calibrate on its images "
                       f"({bias.get('dataset')}, split {bias.get('split')}) to measure it at the new one")


@app.command("export")
def export_command(
    checkpoint: Path = checkpoint_option("e.g. RUN/best.pt"),
    out: Path = out_option("file", "the slim checkpoint for inference (half precision)"),
    card: bool = typer.Option(True, "--card/--no-card", help="Also write the model card NAME.md beside it."),
    test_metrics: Optional[List[Path]] = typer.Option(None, "--test-metrics", help="cda_metrics.json files of "
                                                      "`train evaluate` to put in the card (repeatable)."),
) -> None:
    """Keep only what inference needs, in half precision (the shipped checkpoints/ files), with a model card."""
    check_writable(out, "--out", "file")
    run_dir = Path(checkpoint).parent
    inputs = {"--checkpoint": checkpoint, "--checkpoint's run history.json": run_dir / "history.json",
              "--checkpoint's run manifest.json": run_dir / "manifest.json",
              **{f"--test-metrics #{k + 1}": p for k, p in enumerate(test_metrics or [])}}
    check_output_outside_inputs(out, inputs, flag="--out")
    if card:
        card_path = out.with_suffix(".md")
        if os.path.realpath(card_path) == os.path.realpath(out):
            raise InputError(f"--out, {str(out)!r}: the model card NAME.md would overwrite the exported checkpoint; "
                             "name the checkpoint .pt (or pass --no-card)")
        check_writable(card_path, "--out (its model card NAME.md)", "file")
        check_output_outside_inputs(card_path, inputs, flag="--out (its model card NAME.md)")
    for path in export_with_card(checkpoint, out, card=card, test_metrics=test_metrics or []):
        typer.echo(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB)" if path == out else f"wrote {path}")


@app.command("adapt")
def adapt_command(
    checkpoint: Path = checkpoint_option("the detector trained on renders, e.g. checkpoints/cda_cpu.pt"),
    images: Path = typer.Option(..., "--images", help="Folder of the mission's own unlabelled images (JPEG, "
                                                      "8/16-bit PNG or TIFF, any size)."),
    dataset: Path = dataset_option("the render dataset mixed in (its train and val splits)"),
    out: Path = out_option("file", "the adapted checkpoint (work folder OUT.adapt/ beside it, resumable)"),
    config: Optional[Path] = config_option("adaptation settings (training.adapt.AdaptConfig fields)"),
    overrides: List[str] = set_option(),
    device: str = device_option("where the network runs: cpu or cuda"),
    progress: bool = progress_option(),
) -> None:
    """Self-training on unlabelled images: confident detections become labels, mixed with the renders."""
    _check_run_flags(device)
    check_writable(out, "--out", "file")
    inputs = {"--checkpoint": checkpoint, **dataset_inputs(dataset),
              **{f"--images ({p.name})": p for p in image_files(images)}}
    check_output_outside_inputs(out, inputs, flag="--out")
    resolved = load_adapt_config(config, overrides or ())
    summary = adapt_checkpoint(checkpoint, images, dataset, out, resolved, device=device, progress=progress,
                               echo=typer.echo)
    best = summary["best"]
    line = (f"; best epoch on the validation renders: precision {best['precision']:.3f}, recall {best['recall']:.3f}, "
            f"F1 {best['f1']:.3f} at {best['threshold']:.2f}") if best else ""
    typer.echo(f"adapted on {summary['pseudo_labels']} pseudo-labels{line} -> {out}")
    if summary.get("calibration_note"):
        typer.echo(summary["calibration_note"])


main = make_main(app)

if __name__ == "__main__":
    main()
