"""``train evaluate``: a checkpoint judged on a dataset split as the paper's Table 3 does.

Precision, recall, F1, detections and true positives per image at the best-F1 confidence
threshold (or a given one), with one-to-one greedy matching at mask IoU > 0.5
(:mod:`training.engine`); F1 and detections per image by solar-angle bin (the paper's Fig. 8);
recall by crater-size bin; and the ellipse quality of the true positives (centre, axis and angle
errors of the fitted ellipse against the ground-truth ellipse), since navigation consumes
ellipses, not masks. A precision-recall plot is written beside the JSON.

``train calibrate`` (:func:`calibrate_checkpoint`): the same network run on calibration images, its
true positives matched again at a looser mask IoU (``CALIBRATION_MATCH_IOU``), the median errors of
their ellipses stored in the checkpoint for ``stella detect`` to subtract.
"""

from __future__ import annotations

import io
import math
import numbers
import os
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from stella.errors import InputError
from stella.io import atomic_write_bytes, atomic_write_json, build_manifest, sha256_file
from stella.io.dataset import Dataset
from stella.io.runner import run_items
from training.checkpoint import (
    ELLIPSE_BIAS_FIELDS,
    apply_ellipse_bias,
    checkpoint_config,
    disk_full_as_input_error,
    ellipse_bias,
    ellipse_offsets,
    image_offsets,
    load_checkpoint,
    load_detector,
    save_checkpoint,
    validate_checkpoint,
)
from training.data import annotations_by_image, ground_truth_rles, load_image, read_grey_image, shown_annotations
from training.engine import SweepAccumulator, greedy_match, mask_ious
from training.inference import predict, predicted_ellipse, prediction_to_ellipses, sun_in_images
from training.tiles import TileSettings, detect_coarser_levels, merge_pyramid_levels
from training.train import pick_validation_ids

#: The paper's Table 3 (STELLA paper, section 5.2).
PAPER_TABLE3 = {
    "CRESENT+": {"precision": 0.82, "recall": 0.64, "f1": 0.71, "detections_per_image": 64.16,
                 "true_positives_per_image": 52.66},
    "CRESENT-365": {"precision": 0.36, "recall": 0.24, "f1": 0.27, "detections_per_image": 54.76,
                    "true_positives_per_image": 23.18},
}
SOLAR_BINS_DEG = (0.0, 30.0, 45.0, 60.0, 75.0, 90.0, 180.0)
SIZE_BINS_PX = (0.0, 5.0, 10.0, 20.0, 50.0, math.inf)
#: Bins of a label's contrast (``stella.geometry.visibility.label_contrast``: about 1 for a crater the
#: image does not show, several for a shadow or a lit wall; 1.3 is the moon detector's training filter).
CONTRAST_BINS = (0.0, 1.3, 1.6, 2.0, 3.0, math.inf)
#: The contrast floors of :func:`_f1_by_visibility`: which labels an image plainly shows.
VISIBILITY_CONTRASTS = (1.3, 1.6, 2.0, 3.0)
#: The size bins of the calibration (fitted semi-major axis, px; x1.5 steps): a detector's axis and
#: centre errors grow with the crater (the moon-world detector's masks of craters of 20 px and more
#: fell 16 % short of their rims), which a constant cannot follow.
CALIBRATION_SIZE_EDGES_PX = (4.0, 6.0, 9.0, 13.5, 20.25, 30.4, 45.6, 68.3, 102.5)
#: A size bin of the calibration needs this many true positives; fewer leave it at zero.
MIN_SIZE_BIN_TRUE_POSITIVES = 50
DEFAULT_THRESHOLDS = tuple(round(0.05 * k, 2) for k in range(1, 20))
#: The mask IoU a true positive must exceed (the paper's Table 3 and every F1 here).
MATCH_IOU = 0.5
#: The mask IoU of the true positives a calibration measures (``train calibrate --match-iou``).
#: Lower than ``MATCH_IOU`` because that gate censors the very error it measures: a mask at scale
#: s of its crater has IoU s^2 at best, so IoU > 0.5 keeps only masks larger than 0.71 of their
#: craters, and the median of what it keeps understates the bias of a detector that draws craters
#: small. The shipped moon detector on 80 crest-world orbit renders (catalogue craters): a bias
#: -2.387 px from 3,382 true positives at IoU > 0.5, -2.895 px from 4,754 at IoU > 0.3.
CALIBRATION_MATCH_IOU = 0.3

#: Two confidence thresholds closer than this are the same (sweep grids are written to two decimals).
THRESHOLD_TOLERANCE = 1e-9


def _angle_error(theta_a: float, theta_b: float) -> float:
    """The angle between two ellipse orientations (rad, in [0, pi/2]; orientations are modulo pi)."""
    d = (theta_a - theta_b) % math.pi
    return min(d, math.pi - d)


def _prf(tp: int, pred: int, gt: int) -> tuple[float, float, float]:
    """Precision, recall and F1 of ``tp`` true positives among ``pred`` detections and ``gt`` craters (0 if undefined)."""
    precision = tp / pred if pred else 0.0
    recall = tp / gt if gt else 0.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return precision, recall, f1


_WORKER: dict = {}


def _init_evaluator(checkpoint: str, dataset_dir: str, device: str, threads: int | None,
                    tiling: tuple | None = None, samples_iou: float = MATCH_IOU) -> None:
    """Runner ``init``: the detector and the dataset's annotations, once per worker (``tiling``: the
    image pyramid the detections of a ``detection_plan`` come from, a
    :class:`training.tiles.TileSettings` as a tuple; ``samples_iou``: the mask IoU of the second,
    looser matching whose true positives are the ellipse-error samples, :func:`evaluate_checkpoint`)."""

    if threads is not None:
        torch.set_num_threads(int(threads))
    dataset = Dataset(dataset_dir)
    model, ckpt = load_detector(checkpoint, device=device)
    data = checkpoint_config(ckpt, checkpoint).data  # scored on the labels its training kept
    _WORKER.update(model=model, device=device, dataset=dataset, annotations=annotations_by_image(dataset),
                   label_filter=(data.min_label_contrast, data.label_contrast_below_px),
                   tiling=None if tiling is None else TileSettings(*tiling), samples_iou=float(samples_iou))


def _evaluate_image(image_id: int) -> dict:
    """Runner ``task``: predictions of one image matched to its ground truth (all scores >= 0.05)."""
    return _evaluate_prediction(image_id)[0]


def _evaluate_and_detect_image(task: tuple[int, str, float, tuple]) -> tuple[dict, tuple]:
    """Runner ``task`` of :func:`evaluate_checkpoint` with a ``detection_plan``: one network run gives
    both the evaluation record and the image's detections as ``stella detect`` writes them
    (``task`` is one of the plan's tasks: image id, path, threshold, calibration offsets). With an
    image pyramid (``levels`` > 1) the detections are the pyramid's, that run of the network its
    finest level (:func:`training.tiles.detect_coarser_levels`); the record stays that of the
    finest level."""
    image_id, path, threshold, offsets = task
    record, prediction = _evaluate_prediction(int(image_id))
    bias = np.asarray(offsets, dtype=float)
    ellipses, scores = prediction_to_ellipses(prediction.above(threshold), bias)
    seconds = record["seconds"]
    tiling = _WORKER["tiling"]
    if tiling is not None and tiling.levels > 1:
        t0 = time.perf_counter()
        # read as stella detect reads it (resampled in its own type), so both give the same craters
        coarser = detect_coarser_levels(_WORKER["model"], read_grey_image(path), threshold, levels=tiling.levels,
                                        bias=bias, device=_WORKER["device"], level_thresholds=tiling.thresholds or None)
        ellipses, scores = merge_pyramid_levels([(ellipses, scores), *coarser], handoff_px=tiling.handoff_px)
        seconds += time.perf_counter() - t0
    return record, (int(image_id), ellipses, scores, seconds)


def _evaluate_prediction(image_id: int):
    """The evaluation record of one image and the network's prediction it came from."""
    dataset = _WORKER["dataset"]
    path = dataset.image_path(int(image_id))
    if not path.is_file():
        raise InputError(f"{path}: image not found (the dataset has no rendered image {int(image_id)})")
    image = load_image(path)
    every = _WORKER["annotations"].get(int(image_id), [])
    anns = shown_annotations(image, every, *_WORKER["label_filter"])
    t0 = time.perf_counter()
    prediction = predict(_WORKER["model"], [image], device=_WORKER["device"])[0]
    seconds = time.perf_counter() - t0
    # IoU with every label of the image; the tables match the shown ones (the same matches as on
    # their columns alone), and every label's pairs above MATCH_IOU are kept for _f1_by_visibility.
    shown_ids = {id(a) for a in anns}
    shown = np.array([id(a) in shown_ids for a in every], dtype=bool)
    iou_all = mask_ious(prediction, ground_truth_rles(every))
    iou = iou_all[:, shown]
    matched = greedy_match(iou, MATCH_IOU)
    d_pair, g_pair = np.nonzero(iou_all > MATCH_IOU)
    pairs = np.column_stack([d_pair, g_pair, iou_all[d_pair, g_pair]]).reshape(-1, 3)
    samples_iou = _WORKER.get("samples_iou", MATCH_IOU)
    # The ellipse-error samples' own matching (train calibrate's --match-iou), from the same IoUs.
    sampled = matched if samples_iou == MATCH_IOU else greedy_match(iou, samples_iou)
    gt_ell = np.array([[a["ellipse"][k] for k in ("x_px", "y_px", "a_px", "b_px", "theta_rad")]
                       if "ellipse" in a else [np.nan] * 5 for a in anns]).reshape(-1, 5)
    # Ellipses of the matched predictions (fitted once; the threshold is applied later).
    fits = np.full((prediction.scores.size, 5), np.nan)
    for d in np.flatnonzero((matched >= 0) | (sampled >= 0)):
        fit = predicted_ellipse(prediction.mask_probs[d], prediction.boxes[d], prediction.image_size)
        if fit is not None:
            fits[d] = fit
    in_catalogue = np.array([bool(a.get("in_catalogue", True)) for a in anns], dtype=bool)
    every_contrast = np.array([float(a["contrast"]) if a.get("contrast") is not None else np.nan for a in every],
                              dtype=float)
    return {"image_id": int(image_id), "scores": prediction.scores, "matched": matched, "sampled": sampled,
            "gt": gt_ell, "contrast": every_contrast[shown], "every_contrast": every_contrast, "pairs": pairs,
            "in_catalogue": in_catalogue, "fits": fits, "n_gt": int(shown.sum()), "seconds": seconds}, prediction


def evaluate_checkpoint(checkpoint: str | Path, dataset_dir: str | Path, split: str = "test",
                        out: str | Path | None = None, threshold: float | None = None, limit: int | None = None,
                        device: str = "cpu", progress: bool = True, thresholds=DEFAULT_THRESHOLDS,
                        workers: int = 1, executor: str = "process", ray_address: str | None = None,
                        threads: int | None = 1, samples: list | None = None, samples_catalogue_only: bool = False,
                        samples_iou: float = MATCH_IOU, detection_plan: Any = None,
                        detections: list | None = None) -> dict:
    """Evaluate a detector checkpoint on a dataset split; returns (and writes) the report dict.

    The driver of the steps: the network over the split (:func:`_network_records` or, with a
    ``detection_plan``, :func:`_planned_records`), the confidence sweep (:func:`_accumulate_sweep`),
    the Table 3 counts (:func:`_table3`), the solar-angle table (:func:`_by_solar_angle`), recall
    by size (:func:`_recall_by_size`), the ellipse quality of the true positives
    (:func:`_true_positive_errors`, :func:`_ellipse_bias_raw`, :func:`_ellipse_quality`) and the
    written report (:func:`_write_report`).

    Parameters
    ----------
    checkpoint : str or Path
        ``train cda`` checkpoint.
    dataset_dir : str or Path
        dataset folder with images and ``annotations.json``.
    split : str
        ``train``, ``val``, ``test`` or ``all``.
    out : str or Path, optional
        Where the report JSON is written (a precision-recall plot ``.pr.png`` beside it);
        None: nothing is written.
    threshold : float, optional
        report at this confidence; None: the threshold of best F1 on this split.
    limit : int, optional
        at most this many images (evenly over the split).
    device : str
        Torch device the network runs on (``cpu``, ``cuda``, ``cuda:N``).
    progress : bool
        Show a progress bar.
    thresholds : sequence of float
        The confidence thresholds of the sweep (default 0.05 to 0.95 in steps of 0.05).
    workers, executor, ray_address : int, str, str or None
        :func:`stella.io.runner.run_items` (one torch thread each).
    threads : int, optional
        Torch threads per worker (None: torch's default).
    samples : list, optional
        if a list, it is extended with one row per true positive at the threshold and mask IoU >
        ``samples_iou``, ``[dx, dy, da, db, ux, uy, solar_deg, a_px]``: the uncorrected fit's errors (px), its image's
        Sun (:func:`training.inference.sun_in_images`) and its semi-major axis (px), what
        :func:`calibrate_checkpoint` fits.
    samples_catalogue_only : bool
        ``samples`` only of true positives whose label is a catalogue crater (``in_catalogue``;
        a label without the key counts as one).
    samples_iou : float
        The mask IoU the true positives of ``samples`` must exceed, a matching of their own
        (``CALIBRATION_MATCH_IOU`` is why it can be lower); every table stays at ``MATCH_IOU``.
    detection_plan : optional
        A detection run laid out by :func:`stella.detect.plan_detection` for exactly the images
        this evaluates (``tasks``, ``key``, ``chunk_dir``, ``threshold``): the same network runs
        then also give each image's detections as ``stella detect`` writes them, at the plan's
        threshold, and the run is resumable (part files in the plan's ``chunk_dir``, keyed by the
        plan's key and the annotations). The caller writes the table (application layer).
    detections : list, optional
        With ``detection_plan``: extended with one ``(image_id, ellipses, scores, seconds)`` per image.

    Returns
    -------
    dict
        The report: ``checkpoint``, ``dataset``, ``split``, ``images``, ``threshold``,
        ``threshold_source``, ``checkpoint_threshold``, ``sweep`` (precision, recall, F1 per
        threshold), ``seconds_per_image``, ``table3``, ``by_solar_angle``, ``recall_by_size``,
        ``recall_by_contrast`` and ``f1_by_visibility`` (:func:`_recall_by_contrast`,
        :func:`_f1_by_visibility`; where the labels record a contrast),
        ``ellipse_bias_raw_px`` and ``ellipse_quality`` (when there are true positives with
        ellipses; errors in px, angles in deg), ``runtime_s`` and, with ``out``, ``manifest``.
    """
    started = time.perf_counter()
    dataset = Dataset(dataset_dir)
    dataset.require("annotations.json")
    ckpt = load_checkpoint(checkpoint)
    ids = pick_validation_ids(dataset, split, limit)
    # (ux, uy, solar angle deg) per image; none in a folder without poses (datagen merge)
    sun = sun_in_images(dataset.poses) if dataset.path("poses.parquet").is_file() else {}
    init_args = (str(checkpoint), str(dataset.root), device, threads,
                 None if detection_plan is None or detection_plan.tiling is None else detection_plan.tiling.as_tuple(),
                 float(samples_iou))
    runner = {"workers": workers, "executor": executor, "ray_address": ray_address}
    if detection_plan is None:
        records = _network_records(ids, init_args, runner, progress)
    else:
        records = _planned_records(detection_plan, dataset, ids, init_args, runner, progress, detections,
                                   float(samples_iou))
        threshold = detection_plan.threshold
    accumulator, infer_s = _accumulate_sweep(records, sun, thresholds)
    if not records:
        raise InputError(f"{dataset.root}: split '{split}' has no images to evaluate")
    best = accumulator.best()
    t = float(threshold) if threshold is not None else best["threshold"]
    report = {"checkpoint": str(checkpoint), "dataset": str(dataset.root), "split": split, "images": len(records),
              "threshold": t, "threshold_source": "given" if threshold is not None else "best F1 on this split",
              "checkpoint_threshold": ckpt.get("threshold"), "sweep": accumulator.table(),
              "min_label_contrast": checkpoint_config(ckpt, checkpoint).data.min_label_contrast,
              "seconds_per_image": infer_s / len(records)}
    report["table3"] = _table3(records, t)
    report["by_solar_angle"] = _by_solar_angle(records, t)
    report["recall_by_size"] = _recall_by_size(records, t)
    for key, table in (("recall_by_contrast", _recall_by_contrast(records, t)),
                       ("f1_by_visibility", _f1_by_visibility(records, t))):
        if table is not None:  # where the labels record their contrast
            report[key] = table
    errors, raw_rows = _true_positive_errors(records, t, ckpt, sun)
    if samples is not None:
        samples.extend(raw_rows if not samples_catalogue_only and samples_iou == MATCH_IOU else
                       _true_positive_errors(records, t, ckpt, sun, catalogue_only=samples_catalogue_only,
                                             matches="sampled")[1])
    bias_raw = _ellipse_bias_raw(raw_rows)
    if bias_raw is not None:
        report["ellipse_bias_raw_px"] = bias_raw
    quality = _ellipse_quality(errors, ckpt)
    if quality is not None:
        report["ellipse_quality"] = quality
    report["runtime_s"] = time.perf_counter() - started
    if out is not None:
        _write_report(report, Path(out), checkpoint, dataset, split, t, limit)
    return report


# -- the steps of evaluate_checkpoint ---------------------------------------------------------------

def _network_records(ids: Sequence[int], init_args: tuple, runner: dict, progress: bool) -> list[dict]:
    """The network over the split: one evaluation record (:func:`_evaluate_prediction`) per image id."""
    return run_items([int(i) for i in ids], _evaluate_image, init=_init_evaluator, init_args=init_args,
                     chunk_size=4, progress="evaluate" if progress else None, unit="image", **runner)


def _planned_records(plan: Any, dataset: Dataset, ids: Sequence[int], init_args: tuple, runner: dict,
                     progress: bool, detections: list | None, samples_iou: float = MATCH_IOU) -> list[dict]:
    """The network over the split as a resumable detection run (``plan``): the records, ``detections`` extended."""
    planned = [int(task[0]) for task in plan.tasks]
    if planned != [int(i) for i in ids]:
        raise ValueError(f"the detection plan covers images {planned[:5]}..., the evaluation {list(ids)[:5]}...")
    key = {**plan.key, "evaluate": sha256_file(dataset.annotations_path)}
    if samples_iou != MATCH_IOU:  # records matched for samples at another IoU are other records
        key["samples_iou"] = samples_iou
    both = run_items(plan.tasks, _evaluate_and_detect_image, init=_init_evaluator, init_args=init_args,
                     chunk_size=plan.chunk_size, chunk_dir=plan.chunk_dir, key=key,
                     progress="detect" if progress else None, unit="image", **runner)
    records = [record for record, _ in both]
    if detections is not None:
        detections.extend(detection for _, detection in both)
    return records


def _accumulate_sweep(records: list[dict], sun: dict, thresholds) -> tuple[SweepAccumulator, float]:
    """The confidence sweep over the records and their total inference seconds; sets each record's
    ``solar_angle_deg`` (NaN for an image without a Sun in ``sun``)."""
    accumulator = SweepAccumulator(np.asarray(thresholds, dtype=float))
    infer_s = 0.0
    for record in records:
        accumulator.add(record["scores"], record["matched"] >= 0, record["n_gt"])
        record["solar_angle_deg"] = sun.get(record["image_id"], (np.nan,) * 3)[2]
        infer_s += record["seconds"]
    return accumulator, infer_s


def _at_threshold(record: dict, t: float, matches: str = "matched") -> tuple[np.ndarray, np.ndarray]:
    """A record's detections kept at confidence ``t`` and, of those, the true positives of its matching
    ``matches`` (``matched`` or ``sampled``; boolean masks)."""
    keep = record["scores"] >= t
    return keep, keep & (record[matches] >= 0)


def _table3(records: list[dict], t: float) -> dict:
    """The paper's Table 3 at threshold ``t``: precision, recall, F1 and detections, true positives and
    ground truth per image."""
    n_pred = n_tp = n_gt = 0
    for rec in records:
        keep, tp_mask = _at_threshold(rec, t)
        n_pred, n_tp, n_gt = n_pred + int(keep.sum()), n_tp + int(tp_mask.sum()), n_gt + rec["gt"].shape[0]
    precision, recall, f1 = _prf(n_tp, n_pred, n_gt)
    n = len(records)
    return {"precision": precision, "recall": recall, "f1": f1, "detections_per_image": n_pred / n,
            "true_positives_per_image": n_tp / n, "ground_truth_per_image": n_gt / n}


def _by_solar_angle(records: list[dict], t: float) -> list[dict]:
    """Precision, recall, F1 and detections per image at threshold ``t`` by solar-angle bin
    (``SOLAR_BINS_DEG``; bins without images and images without a solar angle left out)."""
    solar_rows = {k: [0, 0, 0, 0] for k in range(len(SOLAR_BINS_DEG) - 1)}  # images, pred, tp, gt
    for rec in records:
        s = rec["solar_angle_deg"]
        if np.isfinite(s):
            keep, tp_mask = _at_threshold(rec, t)
            k = int(np.clip(np.searchsorted(SOLAR_BINS_DEG, s, side="right") - 1, 0, len(SOLAR_BINS_DEG) - 2))
            row = solar_rows[k]
            row[0] += 1
            row[1] += int(keep.sum())
            row[2] += int(tp_mask.sum())
            row[3] += rec["gt"].shape[0]
    table = []
    for k, (images, p, tp, g) in solar_rows.items():
        if images:
            pr, rc, f = _prf(tp, p, g)
            table.append({"solar_angle_deg": [SOLAR_BINS_DEG[k], SOLAR_BINS_DEG[k + 1]], "images": images,
                          "precision": pr, "recall": rc, "f1": f, "detections_per_image": p / images,
                          "true_positives_per_image": tp / images})
    return table


def _recall_by_size(records: list[dict], t: float) -> list[dict]:
    """Recall at threshold ``t`` by the ground truth's semi-major axis (``SIZE_BINS_PX``; None for an empty bin)."""
    size_rows = {k: [0, 0] for k in range(len(SIZE_BINS_PX) - 1)}  # gt, found
    for rec in records:
        _, tp_mask = _at_threshold(rec, t)
        g = rec["gt"].shape[0]
        found = np.zeros(g, dtype=bool)
        found[rec["matched"][tp_mask]] = True
        for gi in range(g):
            a = rec["gt"][gi, 2]
            if np.isfinite(a):
                k = int(np.searchsorted(SIZE_BINS_PX, a, side="right") - 1)
                size_rows[k][0] += 1
                size_rows[k][1] += int(found[gi])
    return [{"a_px": [SIZE_BINS_PX[k], SIZE_BINS_PX[k + 1]], "ground_truth": g, "recall": f / g if g else None}
            for k, (g, f) in size_rows.items()]


def _recall_by_contrast(records: list[dict], t: float) -> dict | None:
    """Recall at threshold ``t`` by how plainly the image shows each labelled crater (its ``contrast``,
    ``CONTRAST_BINS``) and by its semi-major axis (``SIZE_BINS_PX``): which labels a detector misses,
    the faint ones or the plain ones. Labels without a contrast (annotations made without images)
    or without an ellipse are counted apart (``labels_unbinned``); None when no label has one, or
    when a record predates the contrast."""
    if not records or any("contrast" not in rec for rec in records):
        return None
    n_size, n_contrast = len(SIZE_BINS_PX) - 1, len(CONTRAST_BINS) - 1
    labels = np.zeros((n_size, n_contrast), dtype=int)
    found = np.zeros((n_size, n_contrast), dtype=int)
    unknown = 0
    for rec in records:
        _, tp_mask = _at_threshold(rec, t)
        hit = np.zeros(rec["gt"].shape[0], dtype=bool)
        hit[rec["matched"][tp_mask]] = True
        a, contrast = rec["gt"][:, 2], rec["contrast"]
        known = np.isfinite(a) & np.isfinite(contrast)
        unknown += int((~known).sum())
        i = np.searchsorted(SIZE_BINS_PX, a[known], side="right") - 1
        j = np.clip(np.searchsorted(CONTRAST_BINS, contrast[known], side="right") - 1, 0, n_contrast - 1)
        np.add.at(labels, (i, j), 1)
        np.add.at(found, (i, j), hit[known].astype(int))
    if not labels.any():
        return None
    column_labels, column_found = labels.sum(axis=0), found.sum(axis=0)
    return {"contrast_edges": [float(e) for e in CONTRAST_BINS], "a_px_edges": [float(e) for e in SIZE_BINS_PX],
            "ground_truth": labels.tolist(),
            "recall": [[f / g if g else None for f, g in zip(fr, gr)] for fr, gr in zip(found.tolist(), labels.tolist())],
            "ground_truth_by_contrast": column_labels.tolist(),
            "recall_by_contrast": [f / g if g else None for f, g in zip(column_found.tolist(), column_labels.tolist())],
            "labels_unbinned": unknown}


def _f1_by_visibility(records: list[dict], t: float, contrasts: Sequence[float] | None = None) -> list[dict] | None:
    """P, R and F1 at threshold ``t`` against the labels of contrast at least C (at any size), for each
    C of ``contrasts``: the craters an image plainly shows. The fainter labels are ignored, not
    dropped: a detection that matches no scored label but one of them (mask IoU > ``MATCH_IOU``) is
    neither a true nor a false positive (COCO's treatment of its crowd regions). Every label of each
    image enters, also those the checkpoint's training filter leaves out of the other tables. None
    when a record predates the pairs or a label has no contrast. ``contrasts``: None for
    ``VISIBILITY_CONTRASTS``."""
    contrasts = VISIBILITY_CONTRASTS if contrasts is None else contrasts
    if not records or any("pairs" not in rec for rec in records):
        return None
    if any(not np.isfinite(rec["every_contrast"]).all() for rec in records):
        return None
    pairs_by_detection = []  # per record: detection -> [(IoU, label), ...] above the gate
    for rec in records:
        by_detection: dict[int, list] = {}
        for d, g, value in rec["pairs"]:
            by_detection.setdefault(int(d), []).append((float(value), int(g)))
        pairs_by_detection.append(by_detection)
    rows = []
    for c in contrasts:
        tp = fp = ignored = labels = 0
        for rec, by_detection in zip(records, pairs_by_detection):
            scored = rec["every_contrast"] >= c
            labels += int(scored.sum())
            keep = np.flatnonzero(rec["scores"] >= t)  # by descending score
            free = scored.copy()
            for d in keep:
                candidates = by_detection.get(int(d), [])
                # the free label of largest IoU, the lowest index on a tie (as greedy_match's argmax)
                best = max(((v, -g) for v, g in candidates if free[g]), default=None)
                if best is not None:
                    free[-best[1]] = False
                    tp += 1
                elif any(not scored[g] for _, g in candidates):
                    ignored += 1
                else:
                    fp += 1
        precision, recall, f1 = _prf(tp, tp + fp, labels)
        rows.append({"min_contrast": float(c), "labels": labels, "true_positives": tp, "false_positives": fp,
                     "ignored_detections": ignored, "precision": precision, "recall": recall, "f1": f1})
    return rows


def format_f1_by_visibility(rows: list[dict]) -> str:
    """One line: F1 (P / R) against the labels of each contrast floor, fainter ones ignored.

    Parameters
    ----------
    rows : list of dict
        :func:`_f1_by_visibility`'s rows (``min_contrast``, ``labels``, ``precision``, ``recall``, ``f1``).

    Returns
    -------
    str
        The line.
    """
    cells = ", ".join(f"{r['min_contrast']:g}: {r['f1']:.3f} ({r['precision']:.3f} / {r['recall']:.3f}, "
                      f"{r['labels']} labels)" for r in rows)
    return f"F1 (P / R) on the labels of contrast >= C at any size, fainter ones ignored: {cells}"


def format_recall_by_contrast(table: dict) -> str:
    """One line: the recall of each contrast bin over every size (labels in brackets).

    Parameters
    ----------
    table : dict
        :func:`_recall_by_contrast`'s table.

    Returns
    -------
    str
        The line; bins without labels are left out.
    """
    edges = table["contrast_edges"]
    cells = []
    for k, (recall, n) in enumerate(zip(table["recall_by_contrast"], table["ground_truth_by_contrast"])):
        if n:
            span = f">= {edges[k]:g}" if math.isinf(edges[k + 1]) else f"{edges[k]:g}-{edges[k + 1]:g}"
            cells.append(f"{span}: {recall:.3f} ({n})")
    return "recall by label contrast: " + ", ".join(cells)


def _true_positive_errors(records: list[dict], t: float, ckpt: dict, sun: dict,
                          catalogue_only: bool = False, matches: str = "matched") -> tuple[list, list]:
    """The ellipse errors of the true positives at threshold ``t``: rows ``[centre, da, db, angle, a, dx, dy,
    fit b/a, label b/a]`` of the fits as ``stella detect`` writes them (calibrated), and rows
    ``[dx, dy, da, db, ux, uy, solar, a]`` of the uncorrected fits (px, rad, deg; ``a`` the fit's semi-major
    axis); ``catalogue_only``: of catalogue craters' labels only; ``matches``: the records' matching that
    makes a true positive (``matched``, IoU > ``MATCH_IOU``, or ``sampled``, the samples' own gate)."""
    if matches not in ("matched", "sampled"):
        raise ValueError(f"matches must be 'matched' or 'sampled', not {matches!r}")
    errors, raw_rows = [], []
    for rec in records:
        matched = rec[matches]  # a record without its "sampled" matching is an error, not the 0.5 one
        _, tp_mask = _at_threshold(rec, t, matches)
        image_sun = sun.get(rec["image_id"])
        offsets = image_offsets(ckpt, image_sun)
        in_catalogue = rec.get("in_catalogue")
        for d in np.flatnonzero(tp_mask):
            if catalogue_only and in_catalogue is not None and not in_catalogue[matched[d]]:
                continue
            raw, gt = rec["fits"][d], rec["gt"][matched[d]]
            if np.isfinite(raw).all() and np.isfinite(gt).all():
                raw_rows.append([*(raw[:4] - gt[:4]), *(image_sun if image_sun is not None else (np.nan,) * 3),
                                 raw[2]])
                fit = apply_ellipse_bias(raw[None], offsets)[0]  # as stella detect writes it
                errors.append([math.hypot(fit[0] - gt[0], fit[1] - gt[1]), fit[2] - gt[2], fit[3] - gt[3],
                               _angle_error(fit[4], gt[4]) if gt[2] / gt[3] > 1.2 else np.nan, gt[2],
                               fit[0] - gt[0], fit[1] - gt[1], fit[3] / fit[2], gt[3] / gt[2]])
    return errors, raw_rows


def _ellipse_bias_raw(raw_rows: list) -> dict | None:
    """What ``train calibrate`` stores: the median error of the uncorrected fits (None without any)."""
    raw = np.array(raw_rows, dtype=float).reshape(-1, 8)[:, :4]
    if not raw.shape[0]:
        return None
    return {**{k: float(v) for k, v in zip(ELLIPSE_BIAS_FIELDS, np.median(raw, axis=0))},
            "true_positives": int(raw.shape[0])}


def _error_stats(values: np.ndarray) -> dict:
    """Median, 90th percentile and mean of the finite values ({} when there are none)."""
    values = values[np.isfinite(values)]
    if not values.size:
        return {}
    return {"median": float(np.median(values)), "p90": float(np.percentile(values, 90)),
            "mean": float(np.mean(values))}


def _ellipse_quality(errors: list, ckpt: dict) -> dict | None:
    """Statistics of the true positives' ellipse errors (:func:`_true_positive_errors`; None without any)."""
    err = np.array(errors).reshape(-1, 9)
    if not err.shape[0]:
        return None
    return {
        "true_positives": int(err.shape[0]),
        "calibration_px": {k: float(v) for k, v in zip(ELLIPSE_BIAS_FIELDS, ellipse_bias(ckpt))},
        "x_error_px": _error_stats(err[:, 5]), "y_error_px": _error_stats(err[:, 6]),
        "centre_error_px": _error_stats(err[:, 0]), "a_error_px": _error_stats(err[:, 1]),
        "b_error_px": _error_stats(err[:, 2]),
        "abs_a_error_px": _error_stats(np.abs(err[:, 1])), "abs_b_error_px": _error_stats(np.abs(err[:, 2])),
        "angle_error_deg (a/b > 1.2)": _error_stats(np.degrees(err[:, 3])),
        # How elongated the fits are against their labels (a detector that rounds its ellipses shows it here).
        "axis_ratio_fit": _error_stats(err[:, 7]), "axis_ratio_label": _error_stats(err[:, 8]),
    }


def _write_report(report: dict, out: Path, checkpoint: str | Path, dataset: Dataset, split: str, t: float,
                  limit: int | None) -> None:
    """The report with its manifest written to ``out`` and its precision-recall plot beside it (both or neither)."""
    report["manifest"] = build_manifest("train evaluate", config={"split": split, "threshold": t, "limit": limit},
                                        inputs={"checkpoint": checkpoint, "annotations": dataset.annotations_path},
                                        counts={"images": report["images"]})
    plot = plot_precision_recall(report, out.with_suffix(".pr.png"))
    try:
        with disk_full_as_input_error(out):
            atomic_write_json(out, report)
    except BaseException:
        plot.unlink(missing_ok=True)  # the plot without its report is half an output
        raise


def calibrate_checkpoint(checkpoint: str | Path, dataset_dirs: str | Path | Sequence[str | Path], out: str | Path,
                         split: str = "val", limit: int | None = None, device: str = "cpu", progress: bool = True,
                         workers: int = 1, executor: str = "process", ray_address: str | None = None,
                         min_true_positives: int = 50, labels: str = "catalogue",
                         match_iou: float = CALIBRATION_MATCH_IOU) -> dict:
    """Measure a detector's ellipse bias on calibration images and write the checkpoint with it.

    The constant part is the median error (fitted minus true, px) of the x, y, a and b of the
    true positives at the checkpoint's threshold (mask IoU above ``match_iou``), the fits taken
    without any earlier calibration. Where the images have a Sun (poses with ``sun_*`` and ``solar_angle_deg``),
    what is left is also binned by solar angle (``SOLAR_BINS_DEG``): the median centre error
    along and across the Sun's direction in the image and the median axis errors, for bins of
    at least ``MIN_BIN_TRUE_POSITIVES`` craters (others 0). ``stella detect`` subtracts the
    constant and the row of each image's solar angle (:func:`training.checkpoint.ellipse_offsets`).
    Small systematic errors matter: a quarter of a pixel on every crater moves a pose by about
    28 m at 100 km range (0.25 px / 887 px focal length x 100 km), and no orbit fit averages it
    away. Use images the detector was not trained on (the validation split, or separate
    calibration datasets), lit and seen as the images to be navigated. By default only the
    labels of catalogue craters count (``in_catalogue``), the craters navigation matches: a
    detector's bias on them can differ from its bias on the smaller background craters (the
    moon-world detector's centre bias on a rendered orbit was about twice as large on them).

    Parameters
    ----------
    checkpoint : str or Path
        a ``train cda`` checkpoint; ``out`` gets a copy of it with ``ellipse_bias`` set.
    dataset_dirs : str, Path or sequence of them
        the calibration images: one or more dataset folders with annotations.json.
    out : str or Path
        Where the calibrated checkpoint is written.
    split : str
        the same split of each dataset (``train``, ``val``, ``test`` or ``all``).
    limit : int, optional
        at most ``limit`` images of each dataset.
    device : str
        as :func:`evaluate_checkpoint`.
    progress : bool
        Show progress bars.
    workers, executor, ray_address : int, str, str or None
        as :func:`evaluate_checkpoint`.
    min_true_positives : int
        fewer true positives than this is an error (a median of a handful of
        craters is no calibration).
    labels : str
        ``catalogue`` (true positives of catalogue craters' labels only) or ``all``.
    match_iou : float
        The mask IoU a calibration sample must exceed, in (0, 0.95] (``CALIBRATION_MATCH_IOU``:
        why it is below the ``MATCH_IOU`` of the F1 tables).

    Returns
    -------
    dict
        the ``ellipse_bias`` stored: ``x_px, y_px, a_px, b_px``, ``true_positives``,
        ``images``, ``dataset`` (the folders, comma-separated), ``split``, ``labels``, ``match_iou``, ``threshold`` and,
        when the images have a Sun, ``by_solar_angle`` (``edges_deg``, ``along_sun_px``,
        ``across_sun_px``, ``a_px``, ``b_px``, ``true_positives``, one value per bin) and, when
        a size bin has enough craters, ``by_size`` (:func:`_size_table`).
    """
    folders = [Path(dataset_dirs)] if isinstance(dataset_dirs, (str, Path)) else [Path(d) for d in dataset_dirs]
    if labels not in ("catalogue", "all"):
        raise InputError(f"--labels, {labels!r}: must be catalogue or all")
    if not (isinstance(match_iou, numbers.Real) and not isinstance(match_iou, bool)
            and 0.0 < float(match_iou) <= 0.95):
        raise InputError(f"--match-iou, {match_iou!r}: must be a mask IoU in (0, 0.95]")
    ckpt = load_checkpoint(checkpoint)
    threshold = float(ckpt["threshold"])
    check_calibration_datasets(folders, split)
    uncalibrated = {k: v for k, v in ckpt.items() if k != "ellipse_bias"}
    rows: list = []
    images = 0
    # The sample rows are the uncorrected fits whatever calibration the checkpoint holds, so the
    # checkpoint itself is evaluated (no temporary copy of it anywhere).
    for folder in folders:
        report = evaluate_checkpoint(checkpoint, folder, split=split, threshold=threshold, limit=limit,
                                     device=device, progress=progress, workers=workers, executor=executor,
                                     ray_address=ray_address, samples=rows,
                                     samples_catalogue_only=labels == "catalogue", samples_iou=float(match_iou))
        images += report["images"]
    names = ", ".join(str(f) for f in folders)
    samples = np.array(rows, dtype=float).reshape(-1, 8)
    if samples.shape[0] < min_true_positives:
        raise InputError(f"{names}: split '{split}' gives {samples.shape[0]} true positives"
                         f"{' of catalogue craters' if labels == 'catalogue' else ''} at threshold "
                         f"{threshold:.2f} and mask IoU > {float(match_iou):g}; a calibration needs at least "
                         f"{min_true_positives}")
    constant = np.median(samples[:, :4], axis=0)
    bias: dict[str, Any] = {**{k: float(v) for k, v in zip(ELLIPSE_BIAS_FIELDS, constant)},
                            "true_positives": int(samples.shape[0]), "images": images, "dataset": names,
                            "split": split, "labels": labels, "match_iou": float(match_iou), "threshold": threshold}
    table = _solar_angle_table(samples, constant)
    if table is not None:
        bias["by_solar_angle"] = table
    by_size = _size_table(samples, bias)
    if by_size is not None:
        bias["by_size"] = by_size
    calibrated = {**uncalibrated, "ellipse_bias": bias}
    validate_checkpoint(calibrated, f"{out} (not written)")  # a median beyond MAX_ELLIPSE_BIAS_PX is no calibration
    save_checkpoint(out, calibrated)
    return bias


def pick_threshold(checkpoint: str | Path, dataset_dir: str | Path, out: str | Path, split: str = "val",
                   limit: int | None = None, device: str = "cpu", progress: bool = True, workers: int = 1,
                   executor: str = "process", ray_address: str | None = None) -> tuple[dict, dict | None]:
    """Re-pick a detector's confidence threshold on renders of the world it is to run in; write the checkpoint.

    ``train cda`` picks the threshold of best validation F1 on the renders it trained with. A
    detector moved to another world (a calibration to crest rims, other relief, other lighting)
    keeps that operating point unless it is picked again: this is the same rule (the lowest
    threshold of best mask F1, ``SweepAccumulator.best``, labels filtered as the checkpoint was
    trained; the checkpoint's own ``eval.score_thresholds``, at mask IoU > 0.5) on another dataset's split. The
    checkpoint is copied with ``threshold`` replaced and
    ``threshold_source`` recording where it came from; its weights and any ``ellipse_bias`` stay
    as they are (a calibration measured at another threshold is reported by the caller: its true
    positives were those of the old threshold). Use renders the detector was not trained on, and
    never the images it is to be scored on.

    Parameters
    ----------
    checkpoint : str or Path
        A ``train cda`` checkpoint.
    dataset_dir : str or Path
        A dataset folder with images, ``annotations.json`` and ``split.json``.
    out : str or Path
        Where the re-thresholded checkpoint is written (may be ``checkpoint`` itself: atomic).
    split : str
        ``train``, ``val``, ``test`` or ``all``.
    limit : int, optional
        At most this many images of the split (evenly over it).
    device : str
        Torch device the network runs on, as :func:`evaluate_checkpoint`.
    progress : bool
        Show a progress bar.
    workers : int
        Worker processes, as :func:`evaluate_checkpoint`.
    executor : str
        ``process`` or ``ray``, as :func:`evaluate_checkpoint`.
    ray_address : str, optional
        A Ray cluster's address (``executor="ray"``).

    Returns
    -------
    source : dict
        The ``threshold_source`` stored: ``dataset``, ``split``, ``images``, ``threshold`` (the new one),
        ``previous`` (the checkpoint's before), ``precision``, ``recall``, ``f1`` at the new threshold,
        ``f1_previous`` (F1 of the same split at the previous threshold, or None when the sweep lacks it).
    ellipse_bias : dict or None
        The checkpoint's calibration, kept as it was (its ``threshold`` says where it was measured).

    Raises
    ------
    stella.errors.InputError
        For a bad checkpoint or dataset, a checkpoint selected at another mask IoU than the tables' 0.5, or a
        split on which no threshold gives a true positive.
    """
    ckpt = load_checkpoint(checkpoint)
    selection = checkpoint_config(ckpt, checkpoint).eval
    if float(selection.iou_threshold) != MATCH_IOU:
        raise InputError(f"{checkpoint}: field 'config.eval.iou_threshold', value {selection.iou_threshold!r}: train "
                         f"threshold matches masks at IoU > {MATCH_IOU:g}, the tables' gate, not the one this "
                         "checkpoint was selected at")
    check_calibration_datasets([Path(dataset_dir)], split)
    report = evaluate_checkpoint(checkpoint, dataset_dir, split=split, limit=limit, device=device,
                                 progress=progress, workers=workers, executor=executor, ray_address=ray_address,
                                 thresholds=selection.score_thresholds)
    sweep = report["sweep"]
    if max(sweep["f1"]) <= 0.0:
        raise InputError(f"{Path(dataset_dir)}: split '{split}' gives no true positive at any threshold of the sweep "
                         f"({report['images']} images; labels filtered as the checkpoint was trained): no F1 to "
                         "pick a threshold by")
    best = sweep["threshold"].index(report["threshold"])  # SweepAccumulator.best: the lowest threshold of best F1
    previous = float(ckpt["threshold"])
    at_previous = [k for k, t in enumerate(sweep["threshold"]) if abs(t - previous) < THRESHOLD_TOLERANCE]
    source = {"dataset": str(Path(dataset_dir)), "split": split, "images": int(report["images"]),
              "threshold": float(report["threshold"]), "previous": previous,
              "precision": float(sweep["precision"][best]), "recall": float(sweep["recall"][best]),
              "f1": float(sweep["f1"][best]),
              "f1_previous": float(sweep["f1"][at_previous[0]]) if at_previous else None}
    picked = {**ckpt, "threshold": source["threshold"], "threshold_source": source}
    validate_checkpoint(picked, f"{out} (not written)")
    save_checkpoint(out, picked)
    return source, ckpt.get("ellipse_bias")


def check_calibration_datasets(folders: Sequence[Path], split: str) -> None:
    """Up front: each calibration dataset has annotations and images in ``split``, and none is given twice
    (the same folder, or another folder with the same ``annotations.json``: its craters would count twice).

    Parameters
    ----------
    folders : sequence of Path
        The calibration dataset folders.
    split : str
        The split the calibration reads of each.

    Returns
    -------
    None
        Raises :class:`stella.errors.InputError` naming the first dataset that fails.
    """
    seen: dict[str, Path] = {}
    for folder in folders:
        dataset = Dataset(folder)
        annotations = dataset.require("annotations.json")
        for key in (os.path.realpath(dataset.root), sha256_file(annotations)):
            if key in seen:
                raise InputError(f"--dataset, {str(folder)!r}: the same dataset as --dataset {str(seen[key])!r} "
                                 "(the same folder or the same annotations.json); its craters would count twice")
            seen[key] = folder
        if dataset.split_ids(split).size == 0:
            raise InputError(f"{dataset.path('split.json')}: field '{split}': the split has no images")


#: A solar-angle bin of the calibration needs this many true positives; fewer leave it at zero.
MIN_BIN_TRUE_POSITIVES = 200


def _size_table(rows: np.ndarray, bias: dict) -> dict | None:
    """The size-dependent part of a calibration: the median of what the constant and solar-angle parts
    leave of each true positive's error, by its fitted semi-major axis (``CALIBRATION_SIZE_EDGES_PX``;
    None when no bin has ``MIN_SIZE_BIN_TRUE_POSITIVES``). Binned by the fit, not the truth: at
    detection time only the fit is known. The centre error is kept twice: along and across the
    Sun's direction in the image (of the craters whose image has a Sun: a shadow's pull grows with
    the crater and turns with the Sun), and in the image frame (all craters, for images without a Sun)."""
    solar_part = {"ellipse_bias": bias}
    lit = np.isfinite(rows[:, 4:7]).all(axis=1)
    # One image's craters share its Sun, so the offsets are worked out once per image, not per crater.
    offsets: dict = {}
    left = np.empty((rows.shape[0], 4))
    for k, row in enumerate(rows):
        sun = tuple(row[4:7]) if lit[k] else None
        if sun not in offsets:
            offsets[sun] = ellipse_offsets(solar_part, sun)
        left[k] = row[:4] - offsets[sun]
    a = rows[:, 7]
    ux, uy = np.where(lit, rows[:, 4], 0.0), np.where(lit, rows[:, 5], 0.0)
    along, across = left[:, 0] * ux + left[:, 1] * uy, -left[:, 0] * uy + left[:, 1] * ux
    edges = CALIBRATION_SIZE_EDGES_PX
    table: dict[str, list] = {"edges_px": [float(e) for e in edges], "x_px": [], "y_px": [], "along_sun_px": [],
                              "across_sun_px": [], "a_px": [], "b_px": [], "true_positives": []}
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (a >= lo) & (a < hi)
        enough = int(m.sum()) >= MIN_SIZE_BIN_TRUE_POSITIVES
        lit_enough = int((m & lit).sum()) >= MIN_SIZE_BIN_TRUE_POSITIVES
        for name, values, ok, where in (("x_px", left[:, 0], enough, m), ("y_px", left[:, 1], enough, m),
                                        ("along_sun_px", along, lit_enough, m & lit),
                                        ("across_sun_px", across, lit_enough, m & lit),
                                        ("a_px", left[:, 2], enough, m), ("b_px", left[:, 3], enough, m)):
            table[name].append(float(np.median(values[where])) if ok else 0.0)
        table["true_positives"].append(int(m.sum()))
    if max(table["true_positives"]) < MIN_SIZE_BIN_TRUE_POSITIVES:
        return None
    return table


def _solar_angle_table(rows: np.ndarray, constant: np.ndarray) -> dict | None:
    """The Sun-dependent part of a calibration from ``[dx, dy, da, db, ux, uy, solar, a]`` rows (or None)."""
    known = np.isfinite(rows[:, 4:7]).all(axis=1)
    if not known.any():
        return None
    r = rows[known, :4] - constant
    ux, uy, solar = rows[known, 4], rows[known, 5], rows[known, 6]
    along, across = r[:, 0] * ux + r[:, 1] * uy, -r[:, 0] * uy + r[:, 1] * ux
    table: dict[str, list] = {"edges_deg": [float(e) for e in SOLAR_BINS_DEG], "along_sun_px": [], "across_sun_px": [],
                              "a_px": [], "b_px": [], "true_positives": []}
    for lo, hi in zip(SOLAR_BINS_DEG[:-1], SOLAR_BINS_DEG[1:]):
        m = (solar >= lo) & (solar < hi)
        enough = int(m.sum()) >= MIN_BIN_TRUE_POSITIVES
        for name, values in (("along_sun_px", along), ("across_sun_px", across), ("a_px", r[:, 2]), ("b_px", r[:, 3])):
            table[name].append(float(np.median(values[m])) if enough else 0.0)
        table["true_positives"].append(int(m.sum()))
    return table


def plot_precision_recall(report: dict, path: str | Path) -> Path:
    """Precision-recall curve over the confidence sweep, the chosen threshold marked.

    Parameters
    ----------
    report : dict
        A report of :func:`evaluate_checkpoint` (``sweep``, ``table3``, ``threshold``, ``dataset``,
        ``split``, ``images``).
    path : str or Path
        The PNG to write.

    Returns
    -------
    Path
        The PNG written.
    """
    import matplotlib  # heavy, optional

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # heavy, optional

    sweep = report["sweep"]
    figure, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    axes[0].plot(sweep["recall"], sweep["precision"], marker=".")
    axes[0].plot(report["table3"]["recall"], report["table3"]["precision"], "r*", ms=12,
                 label=f"threshold {report['threshold']:.2f}")
    for name, ref in PAPER_TABLE3.items():
        axes[0].plot(ref["recall"], ref["precision"], "x", ms=8, label=f"paper {name}")
    axes[0].set_xlabel("recall")
    axes[0].set_ylabel("precision")
    axes[0].set_xlim(0, 1)
    axes[0].set_ylim(0, 1)
    axes[0].legend(fontsize=8)
    for key in ("precision", "recall", "f1"):
        axes[1].plot(sweep["threshold"], sweep[key], label=key)
    axes[1].axvline(report["threshold"], color="grey", ls="--", lw=0.8)
    axes[1].set_xlabel("confidence threshold")
    axes[1].set_ylim(0, 1)
    axes[1].legend(fontsize=8)
    figure.suptitle(f"CDA on {Path(report['dataset']).name} ({report['split']}, {report['images']} images)")
    figure.tight_layout()
    path = Path(path)
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=110)
    plt.close(figure)
    with disk_full_as_input_error(path):
        return atomic_write_bytes(path, buffer.getvalue())


def format_table3(report: dict) -> str:
    """The paper's Table 3 columns for this evaluation, beside the paper's rows.

    Parameters
    ----------
    report : dict
        A report of :func:`evaluate_checkpoint`.

    Returns
    -------
    str
        The table, one line per row, and a line with the threshold, images and seconds per image.
    """
    rows = [("this checkpoint", report["table3"])] + [(f"paper {k}", v) for k, v in PAPER_TABLE3.items()]
    lines = [f"{'':18s} {'precision':>9s} {'recall':>7s} {'F1':>6s} {'det/img':>8s} {'TP/img':>7s}"]
    for name, r in rows:
        lines.append(f"{name:18s} {r['precision']:9.3f} {r['recall']:7.3f} {r['f1']:6.3f} "
                     f"{r['detections_per_image']:8.2f} {r['true_positives_per_image']:7.2f}")
    lines.append(f"threshold {report['threshold']:.2f} ({report['threshold_source']}), {report['images']} images, "
                 f"{report['seconds_per_image']:.2f} s/image inference")
    if report.get("min_label_contrast"):
        lines.append(f"labels: those the images show (contrast >= {report['min_label_contrast']:g}, the checkpoint's "
                     "training filter)")
    if report.get("recall_by_contrast"):
        lines.append(format_recall_by_contrast(report["recall_by_contrast"]))
    if report.get("f1_by_visibility"):
        lines.append(format_f1_by_visibility(report["f1_by_visibility"]))
    quality = report.get("ellipse_quality")
    if quality and quality.get("axis_ratio_fit"):
        lines.append(f"ellipses of the {quality['true_positives']} true positives (medians): centre error "
                     f"{quality['centre_error_px']['median']:.2f} px, a {quality['a_error_px']['median']:+.2f} px, "
                     f"b {quality['b_error_px']['median']:+.2f} px, b/a {quality['axis_ratio_fit']['median']:.3f} "
                     f"against the labels' {quality['axis_ratio_label']['median']:.3f}")
    return "\n".join(lines)
