"""``stella detect``: the crater detector (CDA) on images -> ``detections.parquet``.

Each image runs through the Mask R-CNN of a ``train cda`` checkpoint; each mask above the
confidence threshold (the checkpoint's best-F1 threshold unless given) becomes an ellipse:
:func:`training.inference.predicted_ellipse` traces the 0.5 level of the mask probabilities on
a 4x finer grid, placed as the network's training targets were cut, and :mod:`stella.ellipse_fit`
fits it (outer contour -> OpenCV ``fitEllipse``, or second moments for masks too small for a
contour); the checkpoint's ellipse calibration (``train calibrate``), if any, is subtracted. The
ellipses are written in the detections schema of CONVENTIONS.md with their scores, so ``stella
locate`` reads them unchanged. Work goes in chunks of images, each saved as a part file keyed by
the checkpoint, the threshold and the images, so an interrupted run resumes where it stopped.
torch is imported only when the detector runs.
"""

from __future__ import annotations

import hashlib
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from stella.errors import InputError
from stella.io import atomic_write_json, atomic_write_table, build_manifest, sha256_file
from stella.io.dataset import Dataset

DETECTION_COLUMNS = ("image_id", "x_px", "y_px", "a_px", "b_px", "theta_rad", "score")
IMAGE_SUFFIXES = (".png", ".tif", ".tiff")
#: Ellipses narrower than this (px) are dropped: no crater rim fits in under a pixel.
MIN_SEMI_MINOR_PX = 1.0
CHUNK_IMAGES = 8


@dataclass(frozen=True)
class DetectResult:
    """What :func:`detect_images` wrote."""

    out: Path
    n_images: int
    n_detections: int
    threshold: float
    seconds_per_image: float


def images_of_folder(folder: str | Path) -> list[tuple[int, Path]]:
    """``(image_id, path)`` of every PNG/TIFF in a folder, sorted by id.

    The id is the file name's number when every name is a number (``000123.png`` -> 123),
    otherwise the file's position in name order.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: image folder not found")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
    if not files:
        raise InputError(f"{folder}: no PNG or TIFF images")
    numeric = [re.fullmatch(r"\d+", p.stem) is not None for p in files]
    if all(numeric) and len({int(p.stem) for p in files}) == len(files):
        return sorted(((int(p.stem), p) for p in files), key=lambda item: item[0])
    return list(enumerate(files))


def images_of_dataset(dataset: Dataset, split: str | None = None) -> list[tuple[int, Path]]:
    """``(image_id, path)`` of a dataset's images (a split, or all); missing files are an error."""
    return dataset_images(dataset, dataset.split_ids(split))


def dataset_images(dataset: Dataset, image_ids: Sequence[int]) -> list[tuple[int, Path]]:
    """``(image_id, path)`` of the given images of a dataset; missing files are an error."""
    items = [(int(i), dataset.image_path(int(i))) for i in image_ids]
    missing = [path for _, path in items if not path.is_file()]
    if missing:
        raise InputError(f"{missing[0]}: image not found ({len(missing)} of {len(items)} images of {dataset.root} "
                         "are missing; render them with datagen render)")
    return items


def sun_in_images(poses) -> dict[int, tuple[float, float, float]]:
    """Each image's Sun as the detector's calibration needs it: ``{image_id: (ux, uy, solar_deg)}``.

    ``(ux, uy)``: the unit direction towards the Sun in the image (+x right, +y down), from the
    Sun vector and the attitude (``R_moon_from_cam.T @ sun``, its x and y); ``solar_deg``: the
    poses' ``solar_angle_deg`` (NaN when the table has none). The Sun is known from the ephemeris
    and the attitude from the star tracker, so a spacecraft has the same numbers.
    """
    sun_cam = np.einsum("nji,nj->ni", np.asarray(poses.R_moon_from_cam, float), np.asarray(poses.sun_moon, float))
    planar = np.linalg.norm(sun_cam[:, :2], axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        direction = sun_cam[:, :2] / planar[:, None]
    direction[~(planar > 1e-6)] = np.nan
    names = poses.table.column_names
    solar = (poses.table.column("solar_angle_deg").to_numpy(zero_copy_only=False).astype(float)
             if "solar_angle_deg" in names else np.full(len(poses), np.nan))
    return {int(i): (float(d[0]), float(d[1]), float(a)) for i, d, a in zip(poses.image_id, direction, solar)}


def prediction_to_ellipses(prediction, bias: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Ellipses (N, 5) and scores (N,) of one image's predicted masks (degenerate masks dropped).

    ``bias``: the checkpoint's ellipse calibration ``[x, y, a, b]`` px, subtracted from each fit
    (:func:`training.checkpoint.apply_ellipse_bias`).
    """
    from training.checkpoint import apply_ellipse_bias
    from training.inference import predicted_ellipse

    ellipses, scores = [], []
    for prob, box, score in zip(prediction.mask_probs, prediction.boxes, prediction.scores):
        ellipse = predicted_ellipse(prob, box, prediction.image_size)
        if ellipse is not None:
            ellipses.append(ellipse)
            scores.append(float(score))
    ellipses = np.array(ellipses, dtype=float).reshape(-1, 5)
    if bias is not None:
        ellipses = apply_ellipse_bias(ellipses, bias)  # once per image, all craters together
    keep = np.isfinite(ellipses).all(axis=1) & (ellipses[:, 3] >= MIN_SEMI_MINOR_PX)
    return ellipses[keep], np.asarray(scores, dtype=float)[keep]


_WORKER: dict = {}


def _images_key(items: Sequence[tuple[int, Path]]) -> str:
    """Hash of the image ids, files, sizes and modification times (a changed image is redone)."""
    digest = hashlib.sha256()
    for image_id, path in items:
        stat = Path(path).stat()
        digest.update(f"{image_id}:{Path(path).resolve()}:{stat.st_size}:{stat.st_mtime_ns};".encode())
    return digest.hexdigest()


def _init_detector(checkpoint: str, device: str, threads: int | None) -> None:
    """Runner ``init``: load the detector once per worker."""
    import torch

    from training.checkpoint import load_detector

    if threads is not None:
        torch.set_num_threads(int(threads))
    _WORKER["model"], _ = load_detector(checkpoint, device=device)
    _WORKER["device"] = device


def _detect_task(item: tuple[int, str, float, tuple]) -> tuple[int, np.ndarray, np.ndarray, float]:
    """Runner ``task``: one image -> (image_id, ellipses (N, 5), scores (N,), inference s)."""
    from training.data import load_image
    from training.inference import predict

    image_id, path, threshold, offsets = item
    image = load_image(path)
    started = time.perf_counter()
    prediction = predict(_WORKER["model"], [image], device=_WORKER["device"])[0].above(threshold)
    seconds = time.perf_counter() - started
    ellipses, scores = prediction_to_ellipses(prediction, np.asarray(offsets, dtype=float))
    return int(image_id), ellipses, scores, seconds


def detections_table(results: Sequence[tuple[int, np.ndarray, np.ndarray, float]]) -> pa.Table:
    """The detections schema (CONVENTIONS.md) from per-image ellipses and scores."""
    columns: dict[str, list] = {name: [] for name in DETECTION_COLUMNS}
    for image_id, ellipses, scores, _ in results:
        columns["image_id"].append(np.full(scores.size, image_id, dtype=np.int64))
        for k, name in enumerate(DETECTION_COLUMNS[1:6]):
            columns[name].append(ellipses[:, k].astype(float))
        columns["score"].append(scores.astype(float))
    arrays = {}
    for name in DETECTION_COLUMNS:
        values = np.concatenate(columns[name]) if columns[name] else np.zeros(0)
        arrays[name] = pa.array(values.astype(np.int64) if name == "image_id" else values.astype(float))
    return pa.table(arrays)


def detect_images(checkpoint: str | Path, items: Sequence[tuple[int, Path]], out: str | Path,
                  threshold: float | None = None, device: str = "cpu", threads: int | None = 1,
                  workers: int = 1, executor: str = "process", ray_address: str | None = None,
                  progress: bool = True, source: str | None = None,
                  sun: dict[int, tuple[float, float, float]] | None = None) -> DetectResult:
    """Detect craters on ``items`` = ``[(image_id, path), ...]`` and write ``out`` (Parquet).

    Parameters
    ----------
    checkpoint : a ``train cda`` checkpoint (loaded with ``weights_only=True``).
    items : image ids and files (8- or 16-bit greyscale PNG or TIFF of any size).
    out : the detections table; ``<out stem>.manifest.json`` beside it records the checkpoint,
        the threshold and the file of every image id.
    threshold : confidence threshold (None: the checkpoint's best-F1 threshold).
    device : ``cpu`` or ``cuda``.
    threads : torch threads per worker (1 keeps workers from oversubscribing the cores).
    workers, executor, ray_address : :func:`stella.io.runner.run_items` (resumable chunks).
    sun : each image's Sun (:func:`sun_in_images`) for the Sun-dependent part of the checkpoint's
        ellipse calibration; images without one get its constant part only.

    Returns
    -------
    DetectResult : counts, the threshold used and the mean inference time per image.
    """
    from stella.io.runner import remove_chunks, run_items

    started = time.perf_counter()
    plan = plan_detection(checkpoint, items, out, threshold, device, sun)
    results = run_items(plan.tasks, _detect_task, init=_init_detector, init_args=(str(checkpoint), device, threads),
                        workers=workers, executor=executor, ray_address=ray_address, chunk_size=CHUNK_IMAGES,
                        chunk_dir=plan.chunk_dir, key=plan.key, progress="detect" if progress else None, unit="image")
    result = write_detections(plan, results, threads=threads, source=source, executor=executor, workers=workers,
                              started=started)
    remove_chunks(plan.chunk_dir)
    return result


@dataclass(frozen=True)
class DetectionPlan:
    """What a detection run does: its tasks, its resume key and where it writes."""

    checkpoint: Path
    ckpt: dict
    items: list            # [(image_id, path), ...]
    out: Path
    threshold: float
    device: str
    tasks: list            # [(image_id, path, threshold, calibration offsets), ...]
    key: dict              # resume key of the part files
    chunk_dir: Path        # the part files, beside ``out``


def plan_detection(checkpoint: str | Path, items: Sequence[tuple[int, Path]], out: str | Path,
                   threshold: float | None = None, device: str = "cpu",
                   sun: dict[int, tuple[float, float, float]] | None = None) -> DetectionPlan:
    """Check the inputs of a detection run and lay out its tasks (see :func:`detect_images`)."""
    from training.checkpoint import ellipse_offsets, load_checkpoint
    from training.inference import ELLIPSE_FIT

    out = Path(out)
    if out.exists() and out.is_dir():
        raise InputError(f"{out}: is a folder; --out names the detections file")
    ckpt = load_checkpoint(checkpoint)
    if threshold is None:
        threshold = float(ckpt.get("threshold", 0.5))
    if not 0.0 <= threshold <= 1.0:
        raise InputError(f"--threshold, value {threshold!r}: must lie in [0, 1]")
    sun = sun or {}
    tasks = [(int(image_id), str(path), float(threshold),
              tuple(float(v) for v in ellipse_offsets(ckpt, sun.get(int(image_id))))) for image_id, path in items]
    offsets_sha = hashlib.sha256(repr([task[3] for task in tasks]).encode()).hexdigest()
    key = {"checkpoint": sha256_file(checkpoint), "threshold": threshold, "images": _images_key(items),
           "device": device, "ellipse_fit": ELLIPSE_FIT, "ellipse_offsets": offsets_sha}
    return DetectionPlan(Path(checkpoint), ckpt, list(items), out, float(threshold), device, tasks, key,
                         out.with_name(f".{out.name}.parts"))


def write_detections(plan: DetectionPlan, results: Sequence[tuple[int, np.ndarray, np.ndarray, float]],
                     threads: int | None, source: str | None, executor: str, workers: int,
                     started: float) -> DetectResult:
    """Write the detections table of a run and its manifest (atomically); the run's counts."""
    from training.inference import ELLIPSE_FIT

    table = detections_table(results)
    atomic_write_table(plan.out, table)
    seconds = [r[3] for r in results]
    per_image = float(np.mean(seconds)) if seconds else float("nan")
    manifest = build_manifest(
        "stella detect", config={"threshold": plan.threshold, "device": plan.device, "threads": threads,
                                 "min_semi_minor_px": MIN_SEMI_MINOR_PX, "ellipse_fit": ELLIPSE_FIT},
        inputs={"checkpoint": plan.checkpoint},
        counts={"images": len(plan.items), "detections": table.num_rows},
        source=source, executor=executor, workers=workers, checkpoint_epoch=plan.ckpt.get("epoch"),
        ellipse_calibration=plan.ckpt.get("ellipse_bias"),
        checkpoint_metrics=(plan.ckpt.get("metrics") or {}).get("val"),
        images={str(image_id): str(path) for image_id, path in plan.items},
        seconds_per_image=per_image, runtime_s=time.perf_counter() - started)
    atomic_write_json(plan.out.with_name(plan.out.stem + ".manifest.json"), manifest)
    return DetectResult(out=plan.out, n_images=len(plan.items), n_detections=table.num_rows,
                        threshold=plan.threshold, seconds_per_image=per_image)


def read_detection_counts(path: str | Path) -> dict[int, int]:
    """Detections per image id of a detections table (for reports)."""
    table = pq.read_table(path, columns=["image_id"])
    ids, counts = np.unique(table.column("image_id").to_numpy(), return_counts=True)
    return {int(i): int(c) for i, c in zip(ids, counts)}
