"""``train_one_epoch`` and ``evaluate`` (after torchvision's detection references).

Evaluation follows the paper's CDA metric (section 5.2, Table 3) with the one-to-one matching
of docs/methods.md section 9: predictions, taken by descending score, are each matched to the
unmatched ground-truth crater of largest mask IoU, when that IoU exceeds 0.5. Because the
matching is greedy by score, the matches of the predictions above any confidence threshold are
the first matches of the full list: one pass gives the whole precision/recall/F1 sweep.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, Sequence

import numpy as np
import torch
from pycocotools import mask as mask_utils

from training.inference import Prediction, predict, prediction_rles

# -- matching and the F1 sweep -------------------------------------------------------------------

def greedy_match(iou: np.ndarray, iou_threshold: float = 0.5) -> np.ndarray:
    """One-to-one greedy matching; ``iou`` is (D, G) with predictions sorted by descending score.

    Returns (D,) int64: the matched ground-truth index of each prediction, -1 when unmatched.
    A prediction matches the still-unmatched ground truth of largest IoU, if above the threshold.

    Parameters
    ----------
    iou : numpy.ndarray of shape (D, G)
        Mask IoU of each prediction (rows, by descending score) with each ground-truth crater.
    iou_threshold : float, default 0.5
        The IoU a match must exceed.

    Returns
    -------
    matched : numpy.ndarray of shape (D,), int64
        The ground-truth index of each prediction, -1 when unmatched.
    """
    n_pred, n_gt = iou.shape
    matched = np.full(n_pred, -1, dtype=np.int64)
    if n_pred == 0 or n_gt == 0:
        return matched
    free = np.ones(n_gt, dtype=bool)
    for d in range(n_pred):
        row = np.where(free, iou[d], -1.0)
        g = int(np.argmax(row))
        if row[g] > iou_threshold:
            matched[d] = g
            free[g] = False
    return matched


@dataclass
class SweepAccumulator:
    """Totals over images of detections and true positives at each confidence threshold."""

    thresholds: np.ndarray
    n_images: int = 0
    n_gt: int = 0
    n_pred: np.ndarray = field(default=None)  # type: ignore[assignment]
    n_tp: np.ndarray = field(default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        self.thresholds = np.asarray(self.thresholds, dtype=float)
        self.n_pred = np.zeros(self.thresholds.size, dtype=np.int64)
        self.n_tp = np.zeros(self.thresholds.size, dtype=np.int64)

    def add(self, scores: np.ndarray, is_tp: np.ndarray, n_gt: int) -> None:
        """One image: prediction scores (D,), whether each is a true positive (D,), its GT count.

        Parameters
        ----------
        scores : numpy.ndarray of shape (D,)
            The confidence of each prediction, in [0, 1].
        is_tp : numpy.ndarray of shape (D,), bool
            Whether each prediction is matched to a ground-truth crater.
        n_gt : int
            The image's number of ground-truth craters.
        """
        scores = np.asarray(scores, dtype=float)
        is_tp = np.asarray(is_tp, dtype=bool)
        above = scores[None, :] >= self.thresholds[:, None]
        self.n_pred += above.sum(axis=1)
        self.n_tp += (above & is_tp[None, :]).sum(axis=1)
        self.n_gt += int(n_gt)
        self.n_images += 1

    def table(self) -> dict[str, list[float]]:
        """Precision, recall and F1 at every threshold.

        Returns
        -------
        sweep : dict of str to list
            ``threshold``, ``precision``, ``recall``, ``f1`` (floats) and ``detections``,
            ``true_positives`` (counts), one entry per threshold.
        """
        precision = np.where(self.n_pred > 0, self.n_tp / np.maximum(self.n_pred, 1), 0.0)
        recall = self.n_tp / self.n_gt if self.n_gt else np.zeros_like(precision)
        f1 = np.where(precision + recall > 0, 2 * precision * recall / np.maximum(precision + recall, 1e-12), 0.0)
        return {"threshold": self.thresholds.tolist(), "precision": precision.tolist(),
                "recall": recall.tolist(), "f1": f1.tolist(),
                "detections": self.n_pred.tolist(), "true_positives": self.n_tp.tolist()}

    def best(self) -> dict[str, float]:
        """The paper's Table 3 columns at the threshold of best F1 (the lowest such threshold).

        Returns
        -------
        best : dict of str to float
            ``threshold``, ``precision``, ``recall``, ``f1``, ``detections_per_image``,
            ``true_positives_per_image``, ``ground_truth_per_image`` and ``images`` (an int).
        """
        sweep = self.table()
        k = int(np.argmax(sweep["f1"]))
        n = max(self.n_images, 1)
        return {"threshold": float(sweep["threshold"][k]), "precision": float(sweep["precision"][k]),
                "recall": float(sweep["recall"][k]), "f1": float(sweep["f1"][k]),
                "detections_per_image": float(self.n_pred[k]) / n,
                "true_positives_per_image": float(self.n_tp[k]) / n,
                "ground_truth_per_image": float(self.n_gt) / n, "images": int(self.n_images)}


def match_image(prediction: Prediction, gt_rles: list[dict], iou_threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """Mask IoU (pycocotools) and greedy matches of one image: (iou (D, G), matched (D,)).

    Parameters
    ----------
    prediction : training.inference.Prediction
        The image's D predictions, by descending score.
    gt_rles : list of dict
        The G ground-truth masks as pycocotools RLEs (:func:`training.data.ground_truth_rles`).
    iou_threshold : float
        The mask IoU a match must exceed.

    Returns
    -------
    iou : numpy.ndarray of shape (D, G)
        Mask IoU of each prediction with each ground-truth crater.
    matched : numpy.ndarray of shape (D,), int64
        The matched ground-truth index of each prediction, -1 when unmatched (:func:`greedy_match`).
    """
    iou = mask_ious(prediction, gt_rles)
    return iou, greedy_match(iou, iou_threshold)


def mask_ious(prediction: Prediction, gt_rles: list[dict]) -> np.ndarray:
    """Mask IoU (pycocotools) of one image's predictions with its ground-truth masks.

    Parameters
    ----------
    prediction : training.inference.Prediction
        The image's D predictions, by descending score.
    gt_rles : list of dict
        The G ground-truth masks as pycocotools RLEs (:func:`training.data.ground_truth_rles`).

    Returns
    -------
    iou : numpy.ndarray of shape (D, G)
        Mask IoU of each prediction with each ground-truth crater (zeros when either is empty).
    """
    if len(prediction) == 0 or not gt_rles:
        return np.zeros((len(prediction), len(gt_rles)))
    pred_rles = prediction_rles(prediction)
    return np.asarray(mask_utils.iou(pred_rles, gt_rles, [0] * len(gt_rles)), dtype=float).reshape(
        len(pred_rles), len(gt_rles))


# -- training --------------------------------------------------------------------------------------

def lr_factor(iteration: int, total_iters: int, warmup_iters: int, warmup_factor: float, schedule: str,
              milestones_iters: Sequence[int] = (), gamma: float = 0.1) -> float:
    """Learning-rate multiplier at a global iteration: linear warm-up, then the schedule.

    Parameters
    ----------
    iteration : int
        The global iteration (optimizer step), from 0.
    total_iters : int
        Iterations of the whole run (the cosine schedule's span ends there).
    warmup_iters : int
        Iterations of linear warm-up.
    warmup_factor : float
        The multiplier at iteration 0, rising linearly to 1 at ``warmup_iters``.
    schedule : str
        ``"cosine"``, ``"step"``, or anything else for a constant rate.
    milestones_iters : Sequence of int, optional
        The iterations where the ``"step"`` schedule multiplies by ``gamma``.
    gamma : float, default 0.1
        The ``"step"`` schedule's factor at each milestone.

    Returns
    -------
    factor : float
        The multiplier of the base learning rate.
    """
    factor = 1.0
    if schedule == "cosine":
        span = max(total_iters - warmup_iters, 1)
        progress = min(max(iteration - warmup_iters, 0) / span, 1.0)
        factor = 0.5 * (1.0 + math.cos(math.pi * progress))
    elif schedule == "step":
        factor = gamma ** sum(iteration >= m for m in milestones_iters)
    if iteration < warmup_iters:
        alpha = iteration / max(warmup_iters, 1)
        factor *= warmup_factor * (1 - alpha) + alpha
    return factor


def train_one_epoch(model: torch.nn.Module, optimizer: torch.optim.Optimizer,
                    scheduler: torch.optim.lr_scheduler.LRScheduler, loader: Iterable, device: torch.device,
                    scaler: torch.amp.GradScaler | None = None, clip_grad_norm: float | None = None,
                    on_step: Callable[[int, dict[str, float], float], None] | None = None,
                    progress: Callable[[Iterable], Iterable] | None = None) -> dict[str, float]:
    """One pass over ``loader``; the scheduler steps every iteration. Returns the mean losses.

    ``on_step(global_iteration, losses, lr)`` is called after each step (logging).

    Parameters
    ----------
    model : torch.nn.Module
        The detector (training mode is set here).
    optimizer : torch.optim.Optimizer
        Its optimizer.
    scheduler : torch.optim.lr_scheduler.LRScheduler
        Stepped after every iteration.
    loader : Iterable
        Batches of ``(images, targets)`` lists (:func:`training.data.collate`).
    device : torch.device
        Where the batches are moved.
    scaler : torch.amp.GradScaler or None, optional
        Mixed precision on CUDA (None, or a CPU device: full precision).
    clip_grad_norm : float or None, optional
        Largest gradient norm (None: no clipping).
    on_step : callable or None, optional
        ``on_step(global_iteration, losses, lr)`` after each step.
    progress : callable or None, optional
        Wraps ``loader`` (e.g. ``tqdm``); its ``set_postfix`` is used when present.

    Returns
    -------
    losses : dict of str to float
        The mean of each Mask R-CNN loss and of their sum (``loss``) over the epoch's steps.

    Raises
    ------
    FloatingPointError
        When a step's loss is not finite.
    """
    model.train()
    totals: dict[str, float] = {}
    steps = 0
    iterator = progress(loader) if progress is not None else loader
    use_amp = scaler is not None and device.type == "cuda"
    for images, targets in iterator:
        images = [img.to(device, non_blocking=True) for img in images]
        targets = [{k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v) for k, v in t.items()}
                   for t in targets]
        with torch.autocast(device_type=device.type, enabled=use_amp):
            losses = model(images, targets)
            loss = sum(losses.values())
        if not torch.isfinite(loss):
            raise FloatingPointError(f"training loss is {float(loss)} ({ {k: float(v) for k, v in losses.items()} })")
        optimizer.zero_grad(set_to_none=True)
        if use_amp:
            scaler.scale(loss).backward()
            if clip_grad_norm is not None:
                scaler.unscale_(optimizer)
                torch.nn.utils.clip_grad_norm_(model.parameters(), clip_grad_norm)
            scaler.step(optimizer)
            scaler.update()
        else:
            loss.backward()
            if clip_grad_norm is not None:
                torch.nn.utils.clip_grad_norm_(model.parameters(), clip_grad_norm)
            optimizer.step()
        scheduler.step()
        values = {k: float(v.detach()) for k, v in losses.items()}
        values["loss"] = float(loss.detach())
        for k, v in values.items():
            totals[k] = totals.get(k, 0.0) + v
        steps += 1
        if on_step is not None:
            on_step(scheduler.last_epoch, values, optimizer.param_groups[0]["lr"])
        if hasattr(iterator, "set_postfix"):
            iterator.set_postfix(loss=f"{values['loss']:.3f}", lr=f"{optimizer.param_groups[0]['lr']:.2e}")
    return {k: v / max(steps, 1) for k, v in totals.items()}


# -- evaluation ------------------------------------------------------------------------------------

@dataclass
class EvaluationResult:
    """What :func:`evaluate` measured."""

    best: dict[str, float]
    sweep: dict[str, list[float]]
    per_image: list[dict]
    seconds_per_image: float

    def as_dict(self) -> dict:
        """The result without the per-image records, for JSON.

        Returns
        -------
        result : dict
            ``best``, ``sweep`` and ``seconds_per_image``.
        """
        return {"best": self.best, "sweep": self.sweep, "seconds_per_image": self.seconds_per_image}


def evaluate(model: torch.nn.Module, samples: Iterable[tuple[int, np.ndarray, list[dict]]],
             thresholds: Sequence[float], iou_threshold: float = 0.5, device: torch.device | str = "cpu",
             keep_predictions: bool = False) -> EvaluationResult:
    """CDA precision/recall/F1 swept over confidence thresholds.

    ``samples`` yields ``(image_id, image (H, W) float, ground-truth RLEs)``. ``per_image`` holds,
    for each image, the scores, the matched ground-truth index of each prediction and the best
    IoU of each (and the prediction itself when ``keep_predictions``).

    Parameters
    ----------
    model : torch.nn.Module
        The detector, eval mode.
    samples : Iterable of tuple of (int, numpy.ndarray, list of dict)
        ``(image_id, image, gt_rles)``: the image (H, W) float32 in [0, 1], its ground-truth RLEs.
    thresholds : Sequence of float
        The confidence thresholds of the sweep, in [0, 1].
    iou_threshold : float, default 0.5
        The mask IoU a match must exceed.
    device : torch.device or str, default "cpu"
        Where the network runs.
    keep_predictions : bool, default False
        Keep each image's prediction and IoU matrix in ``per_image``.

    Returns
    -------
    result : EvaluationResult
        The best row, the sweep, the per-image records and the inference time per image, s.
    """
    accumulator = SweepAccumulator(np.asarray(thresholds, dtype=float))
    per_image = []
    elapsed = 0.0
    for image_id, image, gt_rles in samples:
        started = time.perf_counter()
        prediction = predict(model, [image], device=device)[0]
        elapsed += time.perf_counter() - started
        iou, matched = match_image(prediction, gt_rles, iou_threshold)
        accumulator.add(prediction.scores, matched >= 0, len(gt_rles))
        record = {"image_id": int(image_id), "scores": prediction.scores, "matched": matched,
                  "n_gt": len(gt_rles)}
        if keep_predictions:
            record["prediction"] = prediction
            record["iou"] = iou
        per_image.append(record)
    n = max(accumulator.n_images, 1)
    return EvaluationResult(best=accumulator.best(), sweep=accumulator.table(), per_image=per_image,
                            seconds_per_image=elapsed / n)
