"""``train cda``: the training driver. It only wires data, model, engine and checkpoints.

Per epoch: the training samples in a seeded order (sharded over ranks under ``torchrun``),
:func:`training.engine.train_one_epoch`, validation F1 swept over confidence thresholds
(rank 0), TensorBoard logs, ``last.pt`` (every epoch, atomically) and ``best.pt`` (best
validation F1, its threshold inside). ``resume=True`` continues from ``last.pt`` exactly: the
sample order, crops, augmentation and the model's own sampling are seeded by (seed, epoch).
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from stella.config import to_mapping
from stella.errors import InputError
from stella.io import atomic_write_json, build_manifest, git_commit, sha256_file
from stella.io.dataset import Dataset
from training import engine
from training.checkpoint import (
    check_state_fits,
    disk_full_as_input_error,
    load_checkpoint,
    make_checkpoint,
    save_checkpoint,
    validate_checkpoint,
)
from training.config import TrainConfig
from training.data import CraterDataset, annotations_by_image, check_images, collate, load_image, visible_rles
from training.model import build_model, count_parameters
from training.tensorboard import TrainLogger


@dataclass(frozen=True)
class TrainResult:
    """What :func:`train_cda` left in its output folder."""

    out_dir: Path
    epochs_run: int
    best_epoch: int
    best: dict[str, float]
    wall_s: float


def _distributed() -> tuple[int, int]:
    """(rank, world size) under ``torchrun`` (process group initialised here), else (0, 1)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if torch.cuda.is_available() else "gloo")
    return dist.get_rank(), dist.get_world_size()


def epoch_order(n_samples: int, seed: int, epoch: int, rank: int = 0, world: int = 1) -> list[int]:
    """The seeded sample order of one epoch, this rank's share (every rank gets as many).

    Parameters
    ----------
    n_samples : int
        Samples in the epoch (``len(CraterDataset)``).
    seed : int
        The run's seed.
    epoch : int
        The epoch, from 0.
    rank, world : int, optional
        This process's rank and the number of processes (default 0 and 1: not distributed).

    Returns
    -------
    order : list of int
        Sample indices, ``n_samples // world`` of them under several ranks.
    """
    order = np.random.default_rng([seed, epoch, 7]).permutation(n_samples)
    per_rank = n_samples // world if world > 1 else n_samples
    return [int(i) for i in order[rank::world][:per_rank]]


def validation_samples(dataset: Dataset, image_ids: np.ndarray, min_label_contrast: float = 0.0,
                       label_contrast_below_px: float | None = None):
    """``(image_id, image, ground-truth RLEs)`` for :func:`training.engine.evaluate`.

    Parameters
    ----------
    dataset : stella.io.dataset.Dataset
        The dataset folder.
    image_ids : numpy.ndarray of shape (N,), int
        The images to yield, in order.
    min_label_contrast : float, default 0
        Labels of craters the image does not show are left out (``data.min_label_contrast``,
        :func:`training.data.visible_rles`); 0 keeps every label.
    label_contrast_below_px : float or None
        ... for boxes smaller than this only (``data.label_contrast_below_px``).

    Yields
    ------
    image_id : int
        The image's id.
    image : numpy.ndarray of shape (H, W), float32
        Grey levels in [0, 1] (:func:`training.data.load_image`).
    gt_rles : list of dict
        Its ground-truth masks as pycocotools RLEs.
    """
    by_image = annotations_by_image(dataset)
    for image_id in image_ids:
        image = load_image(dataset.image_path(int(image_id)))
        yield int(image_id), image, visible_rles(image, by_image.get(int(image_id), []), min_label_contrast,
                                                 label_contrast_below_px)


def pick_validation_ids(dataset: Dataset, split: str, limit: int | None) -> np.ndarray:
    """The ids of ``split``, at most ``limit`` of them taken evenly over it.

    Parameters
    ----------
    dataset : stella.io.dataset.Dataset
        The dataset folder.
    split : str
        The split's name in ``split.json`` (``"all"``: every image).
    limit : int or None
        Most images to keep (>= 1; None: all).

    Returns
    -------
    image_ids : numpy.ndarray of shape (M,), int64
        Sorted image ids.

    Raises
    ------
    stella.errors.InputError
        For a ``limit`` that is not a whole number >= 1, or an unknown split.
    """
    if limit is not None and (isinstance(limit, bool) or not isinstance(limit, (int, np.integer)) or limit < 1):
        raise InputError(f"--limit, value {limit!r}: must be a whole number >= 1")
    ids = dataset.split_ids(split)
    if limit is not None and ids.size > limit:
        ids = ids[np.linspace(0, ids.size - 1, limit).round().astype(int)]
    return ids


def _check_dataset(dataset: Dataset) -> None:
    dataset.require("annotations.json")
    dataset.require("split.json")
    if not dataset.images_dir.is_dir():
        raise InputError(f"{dataset.images_dir}: folder not found (render the dataset first: datagen render)")


def _check_same_dataset(checkpoint: dict, path: Path, dataset: Dataset, manifest_hash: str | None,
                        annotations_hash: str) -> None:
    """``--resume`` continues on the dataset the run started with (its recorded hashes), or not at all."""
    for field, now, source in (("dataset_annotations_sha256", annotations_hash, dataset.annotations_path),
                               ("dataset_manifest_sha256", manifest_hash, dataset.path("manifest.json"))):
        recorded = checkpoint.get(field)
        if recorded is not None and recorded != now:
            raise InputError(f"{path}: field '{field}', value '{recorded[:16]}...': the run was trained on another "
                             f"dataset ({source} has sha256 {str(now)[:16]}...); resume it on the dataset it "
                             "started with, or start a new --out")


def _write_json(path: Path, obj) -> None:
    with disk_full_as_input_error(path):
        atomic_write_json(path, obj)


def init_weights(model: torch.nn.Module, path: str | Path) -> None:
    """Load a checkpoint's network weights into ``model`` (``init_checkpoint``: fine-tuning).

    Parameters
    ----------
    model : torch.nn.Module
        The detector built from this run's config.
    path : str or pathlib.Path
        The checkpoint (loaded with ``weights_only=True`` and checked field by field).

    Raises
    ------
    stella.errors.InputError
        When the file is no checkpoint or its network is not this config's model.
    """
    checkpoint = load_checkpoint(path)
    validate_checkpoint(checkpoint, path)
    state = {k: v.float() if v.is_floating_point() else v for k, v in checkpoint["model"].items()}
    check_state_fits(state, model, path)
    model.load_state_dict(state)


def train_cda(dataset_dir: str | Path, out_dir: str | Path, config: TrainConfig, resume: bool = False,
              device: str = "cpu", progress: bool = True) -> TrainResult:
    """Train the crater Mask R-CNN on a dataset folder; checkpoints and logs go to ``out_dir``.

    Parameters
    ----------
    dataset_dir : str or pathlib.Path
        A ``datagen dataset`` folder (images, annotations.json, split.json).
    out_dir : str or pathlib.Path
        Run folder: ``last.pt``, ``best.pt``, ``history.json``, ``manifest.json``, ``tb/``.
    config : TrainConfig
        The resolved :class:`TrainConfig`.
    resume : bool, default False
        Continue from ``out_dir/last.pt`` (error if absent).
    device : str, default "cpu"
        ``cpu`` or ``cuda``.
    progress : bool, default True
        Show progress bars.

    Returns
    -------
    result : TrainResult
        The run folder, epochs run, the best epoch and its validation metrics
        (precision, recall, F1 at the best-F1 confidence threshold), wall time s.
    """
    started = time.perf_counter()
    commit = git_commit()  # the code this run trains with, recorded in every checkpoint
    rank, world = _distributed()
    dataset = Dataset(dataset_dir)
    _check_dataset(dataset)
    out = Path(out_dir)
    if device == "cuda" and not torch.cuda.is_available():
        raise InputError("--device cuda: no CUDA device is available here")
    if world > 1 and device == "cuda":
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    torch_device = torch.device(device)
    if config.threads is not None:
        torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)

    train_set = CraterDataset(dataset, config.data.train_split, config.data, config.augment, seed=config.seed)
    val_ids = pick_validation_ids(dataset, config.data.val_split, config.data.max_val_images)
    if val_ids.size == 0:
        raise InputError(f"{dataset.path('split.json')}: field '{config.data.val_split}': the validation split has "
                         "no images (best.pt is chosen on it)")
    check_images(dataset, np.union1d(train_set.image_ids, val_ids), train_set.annotations)
    dataset_hash = dataset.manifest_hash()
    annotations_hash = sha256_file(dataset.annotations_path)
    size = dataset.camera.height_px if config.data.crop_px is None else config.data.crop_px
    model = build_model(config.model, image_size_px=size)
    if config.init_checkpoint is not None and not resume:
        init_weights(model, config.init_checkpoint)
    model = model.to(torch_device)
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.SGD(params, lr=config.optim.lr, momentum=config.optim.momentum,
                                weight_decay=config.optim.weight_decay)
    iters_per_epoch = math.ceil(len(epoch_order(len(train_set), config.seed, 0, rank, world)) / config.batch_size)
    total_iters = iters_per_epoch * config.epochs
    milestones = [m * iters_per_epoch for m in config.optim.milestones]
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda it: engine.lr_factor(
        it, total_iters, config.optim.warmup_iters, config.optim.warmup_factor, config.optim.schedule,
        milestones, config.optim.gamma))
    scaler = torch.amp.GradScaler("cuda") if (config.amp and torch_device.type == "cuda") else None

    start_epoch, best_f1, best_epoch, history = 0, -1.0, -1, []
    best_metrics: dict[str, float] = {}
    if resume:
        last = out / "last.pt"
        checkpoint = load_checkpoint(last)
        if checkpoint.get("config") != to_mapping(config):
            raise InputError(f"{last}: field 'config': the run was started with another config; "
                             "resume with the same config and --set values (or start a new --out)")
        _check_same_dataset(checkpoint, last, dataset, dataset_hash, annotations_hash)
        check_state_fits(checkpoint["model"], model, last)
        for name in ("optimizer", "scheduler"):
            if not checkpoint.get(name):
                raise InputError(f"{last}: field '{name}': missing (an exported checkpoint cannot be resumed)")
        model.load_state_dict(checkpoint["model"])
        try:
            optimizer.load_state_dict(checkpoint["optimizer"])
            scheduler.load_state_dict(checkpoint["scheduler"])
            if scaler is not None and checkpoint.get("scaler"):
                scaler.load_state_dict(checkpoint["scaler"])
        except (ValueError, KeyError, TypeError, RuntimeError) as exc:
            raise InputError(f"{last}: field 'optimizer'/'scheduler': does not fit this run's optimizer "
                             f"({str(exc).strip().splitlines()[0][:120] if str(exc).strip() else type(exc).__name__})") \
                from None
        start_epoch = int(checkpoint["epoch"]) + 1
        history = list(checkpoint.get("history", []))
        best = max(history, key=lambda h: h["val"].get("f1", -1.0)) if history else None
        if best is not None:
            best_f1, best_epoch, best_metrics = best["val"].get("f1", -1.0), best["epoch"], best["val"]
    elif (out / "last.pt").exists():
        raise InputError(f"{out}: already holds a training run (last.pt); pass --resume to continue it "
                         "or choose another --out")

    module = model
    if world > 1:
        module = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[torch_device.index] if torch_device.type == "cuda" else None)
    if rank == 0:  # the manifest first: a run folder that cannot take it is not left behind, even empty
        created = not out.exists()
        out.mkdir(parents=True, exist_ok=True)
        try:
            _write_json(out / "manifest.json", build_manifest(
                "train cda", config=to_mapping(config), seeds={"seed": config.seed},
                inputs={"dataset_manifest": dataset.path("manifest.json"), "annotations": dataset.annotations_path,
                        "split": dataset.path("split.json")},
                counts={"train_images": int(train_set.image_ids.size), "val_images": int(val_ids.size),
                        "samples_per_epoch": len(train_set), "parameters": count_parameters(model)},
                device=device, world_size=world, dataset=str(dataset.root)))
        except BaseException:
            if created and not any(out.iterdir()):
                out.rmdir()
            raise
    logger = TrainLogger(out / "tb") if rank == 0 else None

    for epoch in range(start_epoch, config.epochs):
        epoch_started = time.perf_counter()
        train_set.set_epoch(epoch)
        torch.manual_seed(int(np.random.SeedSequence([config.seed, epoch]).generate_state(1)[0]))
        loader = torch.utils.data.DataLoader(
            train_set, batch_size=config.batch_size, sampler=epoch_order(len(train_set), config.seed, epoch, rank, world),
            collate_fn=collate, num_workers=config.loader_workers, pin_memory=torch_device.type == "cuda")
        bar = (lambda it: tqdm(it, desc=f"epoch {epoch + 1}/{config.epochs}", unit="step", leave=False)) \
            if (progress and rank == 0) else None
        losses = engine.train_one_epoch(module, optimizer, scheduler, loader, torch_device, scaler,
                                        config.optim.clip_grad_norm,
                                        on_step=logger.step if logger is not None else None, progress=bar)
        train_s = time.perf_counter() - epoch_started
        if rank == 0:
            result = engine.evaluate(model, validation_samples(dataset, val_ids, config.data.min_label_contrast,
                                                               config.data.label_contrast_below_px),
                                     config.eval.score_thresholds,
                                     config.eval.iou_threshold, torch_device, keep_predictions=True)
            record = {"epoch": epoch, "train": losses, "val": result.best, "train_s": train_s,
                      "val_s_per_image": result.seconds_per_image}
            history.append(record)
            logger.epoch(epoch, losses, result, dataset, config.eval.log_images)
            is_best = result.best["f1"] > best_f1
            if is_best:
                best_f1, best_epoch, best_metrics = result.best["f1"], epoch, result.best
            checkpoint = make_checkpoint(model, optimizer, scheduler, scaler, epoch, config,
                                         {"val": result.best, "val_sweep": result.sweep}, result.best["threshold"],
                                         dataset_hash, history, commit=commit, annotations_hash=annotations_hash)
            if is_best:
                save_checkpoint(out / "best.pt", checkpoint)
            save_checkpoint(out / "last.pt", checkpoint)
            _write_json(out / "history.json", history)
            if progress:
                tqdm.write(f"epoch {epoch + 1}/{config.epochs}: loss {losses.get('loss', float('nan')):.3f}, "
                           f"val P {result.best['precision']:.3f} R {result.best['recall']:.3f} "
                           f"F1 {result.best['f1']:.3f} at {result.best['threshold']:.2f}, "
                           f"{train_s:.0f} s train, {result.seconds_per_image:.2f} s/val image"
                           + (" (best)" if is_best else ""))
        if world > 1:
            torch.distributed.barrier()
    if logger is not None:
        logger.close()
    if world > 1:
        torch.distributed.destroy_process_group()
    return TrainResult(out_dir=out, epochs_run=config.epochs - start_epoch, best_epoch=best_epoch,
                       best=best_metrics, wall_s=time.perf_counter() - started)

