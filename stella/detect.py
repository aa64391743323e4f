"""``stella detect``: the crater detector (CDA) on images -> ``detections.parquet``.

Each image runs through the Mask R-CNN of a ``train cda`` checkpoint; each mask above the
confidence threshold (the checkpoint's best-F1 threshold unless given) becomes an ellipse:
:func:`training.inference.predicted_ellipse` traces the 0.5 level of the mask probabilities on
a 4x finer grid, placed as the network's training targets were cut, and :mod:`training.ellipse_fit`
fits it (outer contour -> OpenCV ``fitEllipse``, or second moments for masks too small for a
contour); the checkpoint's ellipse calibration (``train calibrate``), if any, is subtracted. The
ellipses are written in the detections schema of docs/conventions.md with their scores, so ``stella
locate`` reads them unchanged. Work goes in chunks of images, each saved as a part file keyed by
the checkpoint, the threshold and the images, so an interrupted run resumes where it stopped.
"""

from __future__ import annotations

import hashlib
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from stella.errors import InputError
from stella.io import atomic_write_json, atomic_write_table, build_manifest, sha256_file
from stella.io.dataset import Dataset
from stella.io.png import check_image_file
from stella.io.runner import hold_output, remove_chunks, run_items
from training.checkpoint import image_offsets, load_checkpoint, load_detector
from training.data import load_image, read_grey_image
from training.evaluation import evaluate_checkpoint
from training.inference import (  # noqa: F401 (MIN_SEMI_MINOR_PX and sun_in_images re-exported)
    ELLIPSE_FIT,
    MIN_SEMI_MINOR_PX,
    predict,
    prediction_to_ellipses,
    sun_in_images,
)
from training.tiles import PYRAMID_HANDOFF_PX, TileSettings, detect_pyramid

DETECTION_COLUMNS = ("image_id", "x_px", "y_px", "a_px", "b_px", "theta_rad", "score")
IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".jpg", ".jpeg")
CHUNK_IMAGES = 8


@dataclass(frozen=True)
class DetectResult:
    """What :func:`detect_images` wrote."""

    out: Path
    n_images: int
    n_detections: int
    threshold: float
    seconds_per_image: float


#: Largest image id (the tables' int64).
MAX_IMAGE_ID = 2**63 - 1
#: Lines of the id mapping that :func:`images_of_folder` prints (the manifest holds all of it).
MAPPING_LINES = 10


def images_of_folder(folder: str | Path, warn: Callable[[str], None] | None = None) -> list[tuple[int, Path]]:
    """``(image_id, path)`` of every PNG/TIFF in a folder, sorted by id.

    The id is the file name's number when every name is a number (``000123.png`` -> 123),
    otherwise the file's position in name order; then ``warn`` (if given) receives one line
    saying so, with the first lines of the mapping (the detections manifest records all of it).
    A numeric name beyond int64 (20 digits and more) is refused.

    Parameters
    ----------
    folder : str or pathlib.Path
        The image folder (files with a suffix of :data:`IMAGE_SUFFIXES`).
    warn : callable or None, optional
        Receives the one-line numbering warning (``warn(line)``).

    Returns
    -------
    items : list of tuple of (int, pathlib.Path)
        ``(image_id, path)``, sorted by id.

    Raises
    ------
    stella.errors.InputError
        For a missing folder, one without images, or a numeric name beyond int64.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: image folder not found")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
    if not files:
        raise InputError(f"{folder}: no PNG or TIFF images")
    numeric = [re.fullmatch(r"[0-9]+", p.stem) is not None for p in files]
    for path, is_number in zip(files, numeric):
        if is_number and int(path.stem) > MAX_IMAGE_ID:
            raise InputError(f"{path}: file name, {path.stem}: as an image id it exceeds int64 "
                             f"(at most {MAX_IMAGE_ID}); rename the file")
    if all(numeric) and len({int(p.stem) for p in files}) == len(files):
        return sorted(((int(p.stem), p) for p in files), key=lambda item: item[0])
    items = list(enumerate(files))
    if warn is not None:
        odd = [p.name for p, is_number in zip(files, numeric) if not is_number]
        why = (f"{len(odd)} file name(s) are not numbers (first: {odd[0]!r})" if odd
               else "two file names give the same number")
        shown = ", ".join(f"{i} <- {p.name}" for i, p in items[:MAPPING_LINES])
        more = f", ... ({len(items) - MAPPING_LINES} more in the manifest)" if len(items) > MAPPING_LINES else ""
        warn(f"warning: --images {folder}: {why}, so every image is numbered by its position in name order: "
             f"{shown}{more}")
    return items


def images_of_dataset(dataset: Dataset, split: str | None = None) -> list[tuple[int, Path]]:
    """``(image_id, path)`` of a dataset's images (a split, or all); missing files are an error.

    Parameters
    ----------
    dataset : stella.io.dataset.Dataset
        The dataset folder.
    split : str or None, optional
        The split's name in ``split.json`` (None or ``"all"``: every image).

    Returns
    -------
    items : list of tuple of (int, pathlib.Path)
        ``(image_id, path)``, by id.

    Raises
    ------
    stella.errors.InputError
        For an unknown split or a missing image file.
    """
    return dataset_images(dataset, dataset.split_ids(split))


def dataset_image_size(dataset: Dataset) -> tuple[int, int] | None:
    """``(width_px, height_px)`` of the dataset's camera, which every image must have (None without camera.json).

    Parameters
    ----------
    dataset : stella.io.dataset.Dataset
        The dataset folder.

    Returns
    -------
    size : tuple of (int, int) or None
        ``(width_px, height_px)``, px; None when the dataset has no ``camera.json``.
    """
    if not dataset.path("camera.json").is_file():
        return None
    camera = dataset.camera
    return int(camera.width_px), int(camera.height_px)


def dataset_images(dataset: Dataset, image_ids: Sequence[int]) -> list[tuple[int, Path]]:
    """``(image_id, path)`` of the given images of a dataset; missing files are an error.

    Parameters
    ----------
    dataset : stella.io.dataset.Dataset
        The dataset folder.
    image_ids : Sequence of int
        The images' ids.

    Returns
    -------
    items : list of tuple of (int, pathlib.Path)
        ``(image_id, path)``, in the order of ``image_ids``.

    Raises
    ------
    stella.errors.InputError
        When an image file is missing.
    """
    items = [(int(i), dataset.image_path(int(i))) for i in image_ids]
    missing = [path for _, path in items if not path.is_file()]
    if missing:
        raise InputError(f"{missing[0]}: image not found ({len(missing)} of {len(items)} images of {dataset.root} "
                         "are missing; render them with datagen render)")
    return items


_WORKER: dict = {}


def images_key(items: Sequence[tuple[int, Path]], image_size: tuple[int, int] | None = None,
               size_from: str = "the dataset's camera.json") -> str:
    """Check every image before any is decoded and hash what it holds (one read of each file).

    Each image must be whole (a PNG's every chunk and CRC), within the pixel limit
    (:func:`stella.io.png.check_image_file`) and, with ``image_size``, of that ``(width, height)``.
    The hash covers each image id, path and the SHA-256 of its bytes, so an image rewritten
    in place (another content under the same name, size and time) is never taken for the old one.

    Parameters
    ----------
    items : Sequence of tuple of (int, pathlib.Path)
        ``(image_id, path)`` of each image.
    image_size : tuple of (int, int) or None, optional
        ``(width_px, height_px)`` every image must have (None: any size).
    size_from : str, optional
        What ``image_size`` comes from, for the message.

    Returns
    -------
    key : str
        SHA-256, hex, of the ids, resolved paths and contents.

    Raises
    ------
    stella.errors.InputError
        For the first unreadable, damaged, oversized or mis-sized image.
    """
    digest = hashlib.sha256()
    for image_id, path in items:
        path = Path(path)
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise InputError(f"{path}: cannot read ({exc.strerror})") from None
        check_image_file(path, data, expected_size=image_size, expected_from=size_from)
        digest.update(f"{int(image_id)}:{path.resolve()}:{hashlib.sha256(data).hexdigest()};".encode())
    return digest.hexdigest()


def _init_detector(checkpoint: str, device: str, threads: int | None, tiling: tuple | None = None) -> None:
    """Runner ``init``: load the detector once per worker (``tiling``: a :class:`TileSettings` as a tuple)."""

    if threads is not None:
        torch.set_num_threads(int(threads))
    _WORKER["model"], _ = load_detector(checkpoint, device=device)
    _WORKER["device"] = device
    _WORKER["tiling"] = None if tiling is None else TileSettings(*tiling)


def _detect_task(item: tuple[int, str, float, tuple]) -> tuple[int, np.ndarray, np.ndarray, float]:
    """Runner ``task``: one image -> (image_id, ellipses (N, 5), scores (N,), inference s)."""

    image_id, path, threshold, offsets = item
    tiling = _WORKER.get("tiling")
    if tiling is not None:  # real imagery: any size, format and scale (training/tiles.py)
        image = read_grey_image(path)
        started = time.perf_counter()
        ellipses, scores = detect_pyramid(_WORKER["model"], image, threshold, bias=np.asarray(offsets, dtype=float),
                                          tile=tiling.tile, overlap=tiling.overlap, scale=tiling.scale,
                                          levels=tiling.levels, device=_WORKER["device"], handoff_px=tiling.handoff_px,
                                          level_thresholds=tiling.thresholds or None)
        return int(image_id), ellipses, scores, time.perf_counter() - started
    image = load_image(path)
    started = time.perf_counter()
    prediction = predict(_WORKER["model"], [image], device=_WORKER["device"], min_score=threshold)[0]
    seconds = time.perf_counter() - started
    ellipses, scores = prediction_to_ellipses(prediction, np.asarray(offsets, dtype=float))
    return int(image_id), ellipses, scores, seconds


def detections_table(results: Sequence[tuple[int, np.ndarray, np.ndarray, float]]) -> pa.Table:
    """The detections schema (docs/conventions.md) from per-image ellipses and scores.

    Parameters
    ----------
    results : Sequence of tuple of (int, numpy.ndarray, numpy.ndarray, float)
        ``(image_id, ellipses, scores, seconds)`` per image: ellipses (N, 5)
        ``[x_px, y_px, a_px, b_px, theta_rad]`` in the image frame, scores (N,) in [0, 1], inference time, s.

    Returns
    -------
    table : pyarrow.Table
        The columns of :data:`DETECTION_COLUMNS`, one row per detection.
    """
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
                  sun: dict[int, tuple[float, float, float]] | None = None,
                  image_size: tuple[int, int] | None = None, notes: Sequence[str] = (),
                  warn: Callable[[str], None] | None = None, tiling: TileSettings | None = None) -> DetectResult:
    """Detect craters on ``items`` = ``[(image_id, path), ...]`` and write ``out`` (Parquet).

    Parameters
    ----------
    checkpoint : str or pathlib.Path
        A ``train cda`` checkpoint (loaded with ``weights_only=True``).
    items : Sequence of tuple of (int, pathlib.Path)
        Image ids and files (8- or 16-bit greyscale PNG or TIFF of any size).
    out : str or pathlib.Path
        The detections table; ``<out stem>.manifest.json`` beside it records the checkpoint,
        the threshold and the file of every image id.
    threshold : float or None, optional
        Confidence threshold, in [0, 1] (None: the checkpoint's best-F1 threshold).
    device : str, default "cpu"
        ``cpu`` or ``cuda``.
    threads : int or None, default 1
        Torch threads per worker (1 keeps workers from oversubscribing the cores).
    workers : int, default 1
        Worker processes; with ``executor`` and ``ray_address``: :func:`stella.io.runner.run_items`
        (resumable chunks).
    executor : str, default "process"
        ``process`` or ``ray``.
    ray_address : str or None, optional
        The Ray cluster to join (None: ``$RAY_ADDRESS``, else a local Ray).
    progress : bool, default True
        Show a progress bar.
    source : str or None, optional
        Recorded in the manifest (where the images came from).
    sun : dict of int to tuple of (float, float, float), optional
        Each image's Sun (:func:`sun_in_images`) for the Sun-dependent part of the checkpoint's
        ellipse calibration; images without one get its constant part only.
    image_size : tuple of (int, int) or None, optional
        ``(width_px, height_px)`` every image must have (a dataset's camera), else one line.
    notes : Sequence of str, optional
        Lines (e.g. :func:`images_of_folder`'s numbering warning) given to ``warn`` once
        every input has passed its checks, so that a refused run prints its one error line only.
    warn : callable or None, optional
        Receives each of ``notes`` (``warn(line)``).
    tiling : TileSettings, optional
        Run each image in overlapping tiles, resampled first (:func:`training.tiles.detect_in_tiles`):
        JPEG, PNG or TIFF of any size, grey or colour. None: each image whole, as rendered datasets are.

    Returns
    -------
    result : DetectResult
        Counts, the threshold used and the mean inference time per image.

    Raises
    ------
    stella.errors.InputError
        For bad settings, a bad checkpoint or image, or an output that cannot be written.
    """

    started = time.perf_counter()
    if tiling is not None and tiling.problem():
        raise InputError(tiling.problem())
    plan = plan_detection(checkpoint, items, out, threshold, device, sun, image_size=image_size, tiling=tiling)
    with hold_output(plan.chunk_dir, output=plan.out):  # one live run per output
        for line in notes if warn is not None else ():
            warn(line)
        results = run_items(plan.tasks, _detect_task, init=_init_detector,
                            init_args=(str(checkpoint), device, threads, None if tiling is None else tiling.as_tuple()),
                            workers=workers, executor=executor,
                            ray_address=ray_address, chunk_size=CHUNK_IMAGES, chunk_dir=plan.chunk_dir, key=plan.key,
                            progress="detect" if progress else None, unit="image")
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
    chunk_size: int = CHUNK_IMAGES  # images per part file
    tiling: TileSettings | None = None  # the tiles and the pyramid, when set

    @property
    def levels(self) -> int:
        """Image-pyramid levels of the run (1 without tiling; training/tiles.py)."""
        return 1 if self.tiling is None else self.tiling.levels


def _as_tuple(offsets: np.ndarray) -> tuple:
    """An image's calibration offsets as plain floats: ``(x, y, a, b)``, or one such row per size bin
    (:func:`training.checkpoint.image_offsets`), for the task tuples and their key."""
    offsets = np.asarray(offsets, dtype=float)
    if offsets.ndim == 1:
        return tuple(float(v) for v in offsets)
    return tuple(tuple(float(v) for v in row) for row in offsets)


def plan_detection(checkpoint: str | Path, items: Sequence[tuple[int, Path]], out: str | Path,
                   threshold: float | None = None, device: str = "cpu",
                   sun: dict[int, tuple[float, float, float]] | None = None,
                   image_size: tuple[int, int] | None = None, tiling: TileSettings | None = None) -> DetectionPlan:
    """Check the inputs of a detection run and lay out its tasks (see :func:`detect_images`).

    Every image is checked (:func:`images_key`) before any is decoded; the part files are keyed
    by the checkpoint's hash, the threshold, the images' contents and every other setting.

    Parameters
    ----------
    checkpoint : str or pathlib.Path
        A ``train cda`` checkpoint.
    items : Sequence of tuple of (int, pathlib.Path)
        ``(image_id, path)`` of each image.
    out : str or pathlib.Path
        The detections table to write (not a folder).
    threshold : float or None, optional
        Confidence threshold, in [0, 1] (None: the checkpoint's).
    device : str, default "cpu"
        ``cpu`` or ``cuda``.
    sun : dict of int to tuple of (float, float, float), optional
        Each image's Sun (:func:`sun_in_images`).
    image_size : tuple of (int, int) or None, optional
        ``(width_px, height_px)`` every image must have.
    tiling : TileSettings or None, optional
        Tiled detection settings (part of the resume key).

    Returns
    -------
    plan : DetectionPlan
        The tasks, the resume key and the part-file folder.

    Raises
    ------
    stella.errors.InputError
        For a folder as ``out``, a bad checkpoint, a threshold outside [0, 1] or a bad image.
    """

    out = Path(out)
    if out.exists() and out.is_dir():
        raise InputError(f"{out}: is a folder; --out names the detections file")
    ckpt = load_checkpoint(checkpoint)
    if tiling is not None and tiling.thresholds:
        if threshold is not None and float(threshold) != float(tiling.thresholds[0]):
            raise InputError(f"--threshold, {threshold!r}: give it or --level-thresholds (whose first value is the "
                             "finest level's threshold), not both")
        threshold = float(tiling.thresholds[0])
    if threshold is None:
        threshold = float(ckpt.get("threshold", 0.5))
    if not 0.0 <= threshold <= 1.0:
        raise InputError(f"--threshold, value {threshold!r}: must lie in [0, 1]")
    sun = sun or {}
    tasks = [(int(image_id), str(path), float(threshold), _as_tuple(image_offsets(ckpt, sun.get(int(image_id)))))
             for image_id, path in items]
    offsets_sha = hashlib.sha256(repr([task[3] for task in tasks]).encode()).hexdigest()
    key = {"checkpoint": sha256_file(checkpoint), "threshold": threshold, "images": images_key(items, image_size),
           "device": device, "ellipse_fit": ELLIPSE_FIT, "ellipse_offsets": offsets_sha,
           "min_semi_minor_px": MIN_SEMI_MINOR_PX}
    if tiling is not None:
        key["tiling"] = tiling.key()
    return DetectionPlan(Path(checkpoint), ckpt, list(items), out, float(threshold), device, tasks, key,
                         out.with_name(f".{out.name}.parts"), tiling=tiling)


def write_detections(plan: DetectionPlan, results: Sequence[tuple[int, np.ndarray, np.ndarray, float]],
                     threads: int | None, source: str | None, executor: str, workers: int,
                     started: float) -> DetectResult:
    """Write the detections table of a run and its manifest (atomically); the run's counts.

    Parameters
    ----------
    plan : DetectionPlan
        The run (:func:`plan_detection`).
    results : Sequence of tuple of (int, numpy.ndarray, numpy.ndarray, float)
        ``(image_id, ellipses (N, 5) px and rad, scores (N,), seconds)`` per image.
    threads : int or None
        Torch threads per worker, recorded.
    source : str or None
        Recorded in the manifest.
    executor : str
        ``process`` or ``ray``, recorded.
    workers : int
        Worker processes, recorded.
    started : float
        ``time.perf_counter()`` at the start of the run, s.

    Returns
    -------
    result : DetectResult
        Counts, the threshold used and the mean inference time per image, s.

    Raises
    ------
    stella.errors.InputError
        When a file cannot be written (the table is removed when its manifest fails).
    """

    table = detections_table(results)
    atomic_write_table(plan.out, table)
    seconds = [r[3] for r in results]
    per_image = float(np.mean(seconds)) if seconds else float("nan")
    manifest = build_manifest(
        "stella detect", config={"threshold": plan.threshold, "device": plan.device, "threads": threads,
                                 "min_semi_minor_px": MIN_SEMI_MINOR_PX, "ellipse_fit": ELLIPSE_FIT,
                                 "tiling": plan.key.get("tiling")},
        inputs={"checkpoint": plan.checkpoint},
        counts={"images": len(plan.items), "detections": table.num_rows},
        source=source, executor=executor, workers=workers, checkpoint_epoch=plan.ckpt.get("epoch"),
        ellipse_calibration=plan.ckpt.get("ellipse_bias"),
        checkpoint_metrics=(plan.ckpt.get("metrics") or {}).get("val"),
        images={str(image_id): str(path) for image_id, path in plan.items},
        seconds_per_image=per_image, runtime_s=time.perf_counter() - started)
    try:
        atomic_write_json(plan.out.with_name(plan.out.stem + ".manifest.json"), manifest)
    except InputError:  # e.g. the disk filled up: a table without its manifest is not a result
        plan.out.unlink(missing_ok=True)
        raise
    return DetectResult(out=plan.out, n_images=len(plan.items), n_detections=table.num_rows,
                        threshold=plan.threshold, seconds_per_image=per_image)


def evaluate_and_detect(checkpoint: str | Path, dataset_dir: str | Path, detections_out: str | Path, *,
                        cda_out: str | Path | None = None, threshold: float | None = None, device: str = "cpu",
                        progress: bool = True, workers: int = 1, executor: str = "process",
                        ray_address: str | None = None, threads: int | None = 1, source: str | None = None,
                        pyramid: int = 1, level_thresholds: Sequence[float] | None = None,
                        handoff_px: float | None = None) -> dict:
    """One network run per image of a dataset gives both its detections table and the detector's metrics.

    With ``pyramid`` > 1 the detections are those of an image pyramid (``stella detect --pyramid``):
    that network run is its finest level and the coarser levels run after it; the metrics stay those
    of the finest level (mask IoU needs the masks, which the pyramid's merge does not keep).

    Parameters
    ----------
    checkpoint : str or pathlib.Path
        A ``train cda`` checkpoint.
    dataset_dir : str or pathlib.Path
        A dataset folder with images, poses and ``annotations.json``; every image is run.
    detections_out : str or pathlib.Path
        The detections table to write, equal to what ``stella detect`` writes for these images at
        ``threshold``, with its manifest beside it. The run resumes from part files beside it,
        keyed by the detection settings and the annotations.
    cda_out : str or pathlib.Path, optional
        Where to write the metrics report (``train evaluate``'s JSON and PR plot).
    threshold : float, optional
        The confidence threshold; None: the checkpoint's.
    device : str, default "cpu"
        ``cpu`` or ``cuda``.
    progress : bool, default True
        Show a progress bar.
    workers : int, default 1
        Worker processes.
    executor : str, default "process"
        ``process`` or ``ray``.
    ray_address : str or None, optional
        The Ray cluster to join.
    threads : int or None, default 1
        Torch threads per worker. ``device`` to ``threads``: as
        :func:`training.evaluation.evaluate_checkpoint`.
    source : str, optional
        Recorded in the detections manifest.
    pyramid : int, default 1
        Image-pyramid levels of the detections (1: the network run alone); part of the resume key.
    level_thresholds : Sequence of float, optional
        With ``pyramid`` > 1: one confidence threshold per level, finest first (the first is the
        metrics' threshold, in place of ``threshold``).
    handoff_px : float, optional
        With ``pyramid`` > 1: the pyramid's handoff size (None: ``training.tiles.PYRAMID_HANDOFF_PX``).

    Returns
    -------
    dict
        :func:`training.evaluation.evaluate_checkpoint`'s report, with ``report["detect"]`` the
        detection run's counts (``out``, ``images``, ``detections``, ``threshold``, ``seconds_per_image``,
        ``pyramid_levels``).
    """
    started = time.perf_counter()
    dataset = Dataset(dataset_dir)
    dataset.require("annotations.json")
    ids = dataset.split_ids("all")
    tiling = None
    if pyramid != 1 or level_thresholds:  # the pyramid alone: renders fit a tile
        tiling = TileSettings(levels=int(pyramid), thresholds=tuple(float(t) for t in level_thresholds or ()),
                              handoff_px=PYRAMID_HANDOFF_PX if handoff_px is None else float(handoff_px))
    if tiling is not None and tiling.problem():
        raise InputError(tiling.problem())
    plan = plan_detection(checkpoint, dataset_images(dataset, ids), detections_out, threshold, device,
                          sun_in_images(dataset.poses), image_size=dataset_image_size(dataset), tiling=tiling)
    found: list = []
    with hold_output(plan.chunk_dir, output=plan.out):  # one live run per output
        report = evaluate_checkpoint(checkpoint, dataset.root, split="all", out=cda_out, device=device,
                                     progress=progress, workers=workers, executor=executor, ray_address=ray_address,
                                     threads=threads, detection_plan=plan, detections=found)
        result = write_detections(plan, found, threads=threads, source=source, executor=executor, workers=workers,
                                  started=started)
        remove_chunks(plan.chunk_dir)
    report["detect"] = {"out": str(result.out), "images": result.n_images, "detections": result.n_detections,
                        "threshold": result.threshold, "seconds_per_image": result.seconds_per_image,
                        "pyramid_levels": plan.levels}
    return report


def read_detection_counts(path: str | Path) -> dict[int, int]:
    """Detections per image id of a detections table (for reports).

    Parameters
    ----------
    path : str or pathlib.Path
        A detections table (Parquet, with ``image_id``).

    Returns
    -------
    counts : dict of int to int
        Image id to its number of detections (images without any are absent).
    """
    table = pq.read_table(path, columns=["image_id"])
    ids, counts = np.unique(table.column("image_id").to_numpy(), return_counts=True)
    return {int(i): int(c) for i, c in zip(ids, counts)}
