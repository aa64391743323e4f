"""``stella detect``: the crater detector (CDA) on images -> ``detections.parquet``.

Each image runs through the Mask R-CNN of a ``train cda`` checkpoint; each mask above the
confidence threshold (the checkpoint's best-F1 threshold unless given) becomes an ellipse
(:mod:`stella.ellipse_fit`: outer contour -> OpenCV ``fitEllipse``, or second moments for masks
too small for a contour), written in the detections schema of CONVENTIONS.md with its score, so
``stella locate`` reads it unchanged. Work goes in chunks of images, each saved as a part file
keyed by the checkpoint, the threshold and the images, so an interrupted run resumes where it
stopped. torch is imported only when the detector runs.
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
from tqdm import tqdm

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
    resumed_images: int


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
    items = [(int(i), dataset.image_path(int(i))) for i in dataset.split_ids(split)]
    missing = [path for _, path in items if not path.is_file()]
    if missing:
        raise InputError(f"{missing[0]}: image not found ({len(missing)} of {len(items)} images of {dataset.root} "
                         "are missing; render them with datagen render)")
    return items


def prediction_to_ellipses(prediction) -> tuple[np.ndarray, np.ndarray]:
    """Ellipses (N, 5) and scores (N,) of one image's predicted masks (degenerate masks dropped)."""
    from stella.ellipse_fit import ellipse_from_mask
    from training.inference import local_mask

    ellipses, scores = [], []
    for prob, box, score in zip(prediction.mask_probs, prediction.boxes, prediction.scores):
        x0, y0, mask = local_mask(prob, box, prediction.image_size)
        ellipse = ellipse_from_mask(mask, x0, y0)
        if ellipse is None or not np.isfinite(ellipse).all() or ellipse[3] < MIN_SEMI_MINOR_PX:
            continue
        ellipses.append(ellipse)
        scores.append(float(score))
    return np.array(ellipses).reshape(-1, 5), np.asarray(scores, dtype=float)


def _empty_columns() -> dict[str, list]:
    return {name: [] for name in DETECTION_COLUMNS}


def _table(columns: dict[str, list]) -> pa.Table:
    arrays = {}
    for name in DETECTION_COLUMNS:
        values = np.concatenate(columns[name]) if columns[name] else np.zeros(0)
        arrays[name] = pa.array(values.astype(np.int64) if name == "image_id" else values.astype(float))
    return pa.table(arrays)


def _run_key(checkpoint_sha: str, threshold: float, items: Sequence[tuple[int, Path]]) -> str:
    digest = hashlib.sha256()
    digest.update(f"{checkpoint_sha}|{threshold:.6f}|".encode())
    for image_id, path in items:
        stat = path.stat()
        digest.update(f"{image_id}:{path.resolve()}:{stat.st_size}:{stat.st_mtime_ns};".encode())
    return digest.hexdigest()[:16]


def detect_images(checkpoint: str | Path, items: Sequence[tuple[int, Path]], out: str | Path,
                  threshold: float | None = None, device: str = "cpu", threads: int | None = None,
                  progress: bool = True, source: str | None = None) -> DetectResult:
    """Detect craters on ``items`` = ``[(image_id, path), ...]`` and write ``out`` (Parquet).

    Parameters
    ----------
    checkpoint : a ``train cda`` checkpoint (loaded with ``weights_only=True``).
    items : image ids and files (8- or 16-bit greyscale PNG or TIFF of any size).
    out : the detections table; ``<out stem>.manifest.json`` beside it records the checkpoint,
        the threshold and the file of every image id.
    threshold : confidence threshold (None: the checkpoint's best-F1 threshold).
    """
    import torch

    from training.checkpoint import load_detector
    from training.data import load_image
    from training.inference import predict

    started = time.perf_counter()
    out = Path(out)
    if out.exists() and out.is_dir():
        raise InputError(f"{out}: is a folder; --out names the detections file")
    if threads is not None:
        torch.set_num_threads(int(threads))
    model, ckpt = load_detector(checkpoint, device=device)
    if threshold is None:
        threshold = float(ckpt.get("threshold", 0.5))
    if not 0.0 <= threshold <= 1.0:
        raise InputError(f"--threshold, value {threshold!r}: must lie in [0, 1]")
    checkpoint_sha = sha256_file(checkpoint)
    key = _run_key(checkpoint_sha, threshold, items)
    parts_dir = out.with_name(f".{out.name}.parts-{key}")
    parts_dir.mkdir(parents=True, exist_ok=True)
    chunks = [list(items[k:k + CHUNK_IMAGES]) for k in range(0, len(items), CHUNK_IMAGES)]
    resumed = 0
    infer_s, inferred = 0.0, 0
    bar = tqdm(total=len(items), desc="detect", unit="image", disable=not progress)
    for index, chunk in enumerate(chunks):
        part = parts_dir / f"part-{index:05d}.parquet"
        if part.is_file():
            resumed += len(chunk)
            bar.update(len(chunk))
            continue
        columns = _empty_columns()
        for image_id, path in chunk:
            image = load_image(path)
            t0 = time.perf_counter()
            prediction = predict(model, [image], device=device)[0].above(threshold)
            infer_s += time.perf_counter() - t0
            inferred += 1
            ellipses, scores = prediction_to_ellipses(prediction)
            columns["image_id"].append(np.full(scores.size, image_id, dtype=np.int64))
            for k, name in enumerate(DETECTION_COLUMNS[1:6]):
                columns[name].append(ellipses[:, k])
            columns["score"].append(scores)
            bar.update(1)
        atomic_write_table(part, _table(columns))
    bar.close()
    tables = [pq.read_table(parts_dir / f"part-{k:05d}.parquet") for k in range(len(chunks))]
    table = pa.concat_tables(tables) if tables else _table(_empty_columns())
    atomic_write_table(out, table)
    per_image = infer_s / inferred if inferred else float("nan")
    manifest = build_manifest(
        "stella detect", config={"threshold": threshold, "device": device, "min_semi_minor_px": MIN_SEMI_MINOR_PX},
        inputs={"checkpoint": checkpoint},
        counts={"images": len(items), "detections": table.num_rows},
        source=source, checkpoint_epoch=ckpt.get("epoch"), checkpoint_metrics=ckpt.get("metrics", {}).get("val"),
        images={str(image_id): str(path) for image_id, path in items},
        seconds_per_image=per_image, runtime_s=time.perf_counter() - started)
    atomic_write_json(out.with_name(out.stem + ".manifest.json"), manifest)
    for part in parts_dir.glob("part-*.parquet"):
        part.unlink()
    parts_dir.rmdir()
    return DetectResult(out=out, n_images=len(items), n_detections=table.num_rows, threshold=threshold,
                        seconds_per_image=per_image, resumed_images=resumed)


def read_detection_counts(path: str | Path) -> dict[int, int]:
    """Detections per image id of a detections table (for reports)."""
    table = pq.read_table(path, columns=["image_id"])
    ids, counts = np.unique(table.column("image_id").to_numpy(), return_counts=True)
    return {int(i): int(c) for i, c in zip(ids, counts)}

