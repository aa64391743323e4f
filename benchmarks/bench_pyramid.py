"""The detector by crater size at each level of an image pyramid, and the pyramid's merge (training/tiles.py).

On a ``datagen dataset`` split (by default the validation split: what the pyramid's handoff size
is chosen on), each image is run through :func:`training.tiles.detect_in_tiles` at ``1, 1/2,
1/4, ...`` of its size (``--levels``), and every level's detections are scored against the
ground-truth ellipses by crater size (semi-major axis ``a`` in the image's pixels): a detection
matches an unmatched ground-truth crater when their ellipses' bounding boxes overlap with IoU >=
0.5, greedily by descending score (the rule of ``bench_real.py``). It prints, per size bin, each
level's F1 and the pyramid's (:func:`training.tiles.merge_pyramid_levels`: each level keeps the
craters of its own size window, ``PYRAMID_HANDOFF_PX`` / 2 to ``PYRAMID_HANDOFF_PX`` at that
level), and writes JSON.

    python benchmarks/bench_pyramid.py --dataset runs/moon_train_relief --split val \\
        --checkpoint checkpoints/cda_cpu_moon.pt [--levels 4] [--limit N] \\
        [--level-thresholds T0 T1 ...] [--handoff H [H ...]] [--sweep T ...]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench_real import match_boxes, prf  # noqa: E402

from stella.detect import images_of_dataset  # noqa: E402
from stella.errors import InputError  # noqa: E402
from stella.io import atomic_write_json  # noqa: E402
from stella.io.dataset import Dataset  # noqa: E402
from training.checkpoint import image_offsets, load_detector  # noqa: E402
from training.data import read_grey_image  # noqa: E402
from training.tiles import (  # noqa: E402
    PYRAMID_HANDOFF_PX,
    detect_in_tiles,
    ellipse_boxes,
    merge_pyramid_levels,
    pyramid_window,
)

#: Semi-major-axis bins (px): half-octaves around the handoff size.
SIZE_BINS_PX = [0.0, 4.0, 5.66, 8.0, 11.3, 16.0, 22.6, 32.0, 45.3, 64.0, np.inf]


def score_by_size(runs: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> dict:
    """P / R / F1 overall and per :data:`SIZE_BINS_PX` bin of ``(detections, scores, ground truth)`` per image."""
    bins = np.asarray(SIZE_BINS_PX)
    n_bins = len(bins) - 1
    labels, found, detections, true = (np.zeros(n_bins, dtype=int) for _ in range(4))
    for ellipses, scores, truth in runs:
        matched = match_boxes(ellipse_boxes(ellipses), scores, ellipse_boxes(truth))
        is_tp = np.zeros(len(ellipses), dtype=bool)
        is_tp[matched[matched >= 0]] = True
        gt_bin = np.clip(np.digitize(truth[:, 2], bins) - 1, 0, n_bins - 1)
        det_bin = np.clip(np.digitize(ellipses[:, 2], bins) - 1, 0, n_bins - 1)
        labels += np.bincount(gt_bin, minlength=n_bins)
        found += np.bincount(gt_bin, weights=matched >= 0, minlength=n_bins).astype(int)
        detections += np.bincount(det_bin, minlength=n_bins)
        true += np.bincount(det_bin, weights=is_tp, minlength=n_bins).astype(int)

    def prf(tp_det: int, n_det: int, tp_lab: int, n_lab: int) -> tuple[float, float, float]:
        p = tp_det / n_det if n_det else 0.0
        r = tp_lab / n_lab if n_lab else 0.0
        return p, r, (2 * p * r / (p + r) if p + r else 0.0)

    p, r, f = prf(int(true.sum()), int(detections.sum()), int(found.sum()), int(labels.sum()))
    rows = []
    for b in range(n_bins):
        pb, rb, fb = prf(int(true[b]), int(detections[b]), int(found[b]), int(labels[b]))
        rows.append({"a_px": [float(bins[b]), float(bins[b + 1])], "labels": int(labels[b]),
                     "detections": int(detections[b]), "precision": pb, "recall": rb, "f1": fb})
    return {"precision": p, "recall": r, "f1": f, "labels": int(labels.sum()), "detections": int(detections.sum()),
            "by_size": rows}


def window_sweep(per_level: list[list[tuple[np.ndarray, np.ndarray, np.ndarray]]],
                 thresholds: list[float], handoff_px: float = PYRAMID_HANDOFF_PX) -> list[dict]:
    """Each level's P / R / F1 inside its own size window, at each confidence threshold.

    Parameters
    ----------
    per_level : list (one per level, finest first) of lists of ``(ellipses, scores, truth)`` per image
        Detections at the lowest threshold swept, and the image's ground truth; all in the image's pixels.
    thresholds : list of float
        Confidences to score at.
    handoff_px : float
        The pyramid's handoff size (:func:`training.tiles.pyramid_window`).

    Returns
    -------
    list of dict
        One per level: its window (semi-major axis, px of the full image) and, per threshold, the
        precision, recall and F1 of its detections in that window against the ground truth in it.
    """
    levels, rows = len(per_level), []
    for k, runs in enumerate(per_level):
        lo, hi = (v * 2 ** k for v in pyramid_window(k, levels, handoff_px))
        windowed = []  # per image: the level's detections in its window (boxes, scores) and the labels there
        for ellipses, scores, truth in runs:
            own = (ellipses[:, 2] >= lo) & (ellipses[:, 2] < hi)
            in_window = (truth[:, 2] >= lo) & (truth[:, 2] < hi)
            windowed.append((ellipse_boxes(ellipses[own]), scores[own], ellipse_boxes(truth[in_window])))
        n_lab = sum(len(labels) for _, _, labels in windowed)
        sweep = []
        for t in thresholds:
            tp = n_det = 0
            for boxes, scores, labels in windowed:
                above = scores >= t
                tp += int((match_boxes(boxes[above], scores[above], labels) >= 0).sum())
                n_det += int(above.sum())
            p, r, f1 = prf(tp, n_det, n_lab)
            sweep.append({"threshold": float(t), "precision": p, "recall": r, "detections": n_det, "f1": f1})
        rows.append({"level": k, "a_px": [float(lo), float(hi)], "labels": n_lab, "sweep": sweep})
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataset", type=Path, required=True, help="A datagen dataset (images, gt_ellipses.parquet).")
    parser.add_argument("--split", default="val", help="Its split to score (default val; 'all' for every image).")
    parser.add_argument("--checkpoint", type=Path, default=ROOT / "checkpoints" / "cda_cpu_moon.pt")
    parser.add_argument("--levels", type=int, default=4)
    parser.add_argument("--limit", type=int, default=None, help="Only the first N images of the split.")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", type=Path, default=ROOT / "benchmarks" / "results" / "pyramid.json")
    parser.add_argument("--sweep", type=float, nargs="+", default=None,
                        help="Also score each level in its own size window at these confidence thresholds "
                             "(detection runs at the lowest).")
    parser.add_argument("--level-thresholds", type=float, nargs="+", default=None,
                        help="One confidence threshold per level, finest first, for the levels and their merge "
                             "(default: the checkpoint's at every level).")
    parser.add_argument("--handoff", type=float, nargs="+", default=[PYRAMID_HANDOFF_PX],
                        help=f"Handoff size(s), px at a level (default {PYRAMID_HANDOFF_PX:.1f}); the first is "
                             "the main table's, each one's merge is scored over all sizes.")
    args = parser.parse_args(argv)
    try:
        if not 1 <= args.levels <= 8:
            raise InputError(f"--levels, {args.levels!r}: must lie in [1, 8]")
        torch.set_num_threads(args.threads)
        dataset = Dataset(args.dataset)
        items = images_of_dataset(dataset, None if args.split == "all" else args.split)[: args.limit]
        if not items:
            raise InputError(f"--split, {args.split!r}: no images in {args.dataset}")
        gt_path = args.dataset / "gt_ellipses.parquet"
        if not gt_path.is_file():
            raise InputError(f"{gt_path}: missing (the dataset's ground truth)")
        gt = pq.read_table(gt_path, columns=["image_id", "x_px", "y_px", "a_px", "b_px", "theta_rad"]).to_pydict()
        gt_ids = np.asarray(gt["image_id"])
        gt_ellipses = np.stack([np.asarray(gt[k], dtype=float) for k in ("x_px", "y_px", "a_px", "b_px", "theta_rad")], 1)
        model, ckpt = load_detector(args.checkpoint)
        threshold = float(ckpt.get("threshold", 0.5))
        if args.sweep is not None:
            bad = [t for t in args.sweep if not 0 <= t <= 1]
            if bad:
                raise InputError(f"--sweep, {bad[0]!r}: thresholds must lie in [0, 1]")
        per_level_t = [threshold] * args.levels if args.level_thresholds is None else list(args.level_thresholds)
        if len(per_level_t) != args.levels or not all(0 <= t <= 1 for t in per_level_t):
            raise InputError(f"--level-thresholds, {args.level_thresholds!r}: give {args.levels} thresholds in [0, 1], "
                             "one per level")
        bad = [h for h in args.handoff if not 2 <= h <= 256]
        if bad:
            raise InputError(f"--handoff, {bad[0]!r}: must lie in [2, 256] px")
        detect_at = min(per_level_t + ([] if args.sweep is None else list(args.sweep)))
        bias = np.asarray(image_offsets(ckpt, None), dtype=float)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    started = time.perf_counter()
    per_level: list[list] = [[] for _ in range(args.levels)]
    swept: list[list] = [[] for _ in range(args.levels)]
    merged, seconds = {h: [] for h in args.handoff}, np.zeros(args.levels)
    for image_id, path in items:
        image = read_grey_image(path)
        truth = gt_ellipses[gt_ids == image_id]
        levels = []
        for k in range(args.levels):
            t0 = time.perf_counter()
            ellipses, scores = detect_in_tiles(model, image, detect_at, bias=bias, scale=1.0 / 2 ** k)
            seconds[k] += time.perf_counter() - t0
            keep = scores >= per_level_t[k]
            levels.append((ellipses[keep], scores[keep]))
            per_level[k].append((ellipses[keep], scores[keep], truth))
            swept[k].append((ellipses, scores, truth))
        for handoff in args.handoff:
            merged[handoff].append((*merge_pyramid_levels(levels, handoff_px=handoff), truth))
    result = {"checkpoint": str(args.checkpoint), "dataset": str(args.dataset), "split": args.split,
              "images": len(items), "threshold": threshold, "level_thresholds": per_level_t,
              "handoff_px": args.handoff[0],
              "levels": [{"scale": 1.0 / 2 ** k, "seconds_per_image": seconds[k] / len(items),
                          **score_by_size(per_level[k])} for k in range(args.levels)],
              "pyramid": score_by_size(merged[args.handoff[0]]), "wall_s": time.perf_counter() - started}
    if len(args.handoff) > 1:
        result["by_handoff"] = [{"handoff_px": h, **score_by_size(merged[h])} for h in args.handoff]
    if args.sweep is not None:
        result["window_sweep"] = window_sweep(swept, sorted(args.sweep), args.handoff[0])
    shown = ", ".join(f"{t:.2f}" for t in per_level_t)
    print(f"{args.checkpoint} on {args.dataset} ({args.split}, {len(items)} images), thresholds by level {shown}; "
          f"handoff {args.handoff[0]:.1f} px")
    head = " | ".join(f"1/{2 ** k}" for k in range(args.levels))
    print(f"| a px | labels | F1 at {head} | pyramid F1 (P / R) |\n|---|---|" + "---|" * args.levels + "---|")
    for b, row in enumerate(result["pyramid"]["by_size"]):
        lo, hi = row["a_px"]
        cells = " | ".join(f"{lv['by_size'][b]['f1']:.2f}" for lv in result["levels"])
        print(f"| {lo:g}-{hi:g} | {row['labels']} | {cells} | {row['f1']:.2f} ({row['precision']:.2f} / "
              f"{row['recall']:.2f}) |".replace("-inf", "+"))
    cells = " | ".join(f"{lv['f1']:.3f}" for lv in result["levels"])
    pyr = result["pyramid"]
    print(f"| all | {pyr['labels']} | {cells} | {pyr['f1']:.3f} ({pyr['precision']:.3f} / {pyr['recall']:.3f}) |")
    print("seconds per image by level: " + ", ".join(f"{lv['seconds_per_image']:.2f}" for lv in result["levels"]))
    if "by_handoff" in result:
        bins = result["by_handoff"][0]["by_size"]
        heads = " | ".join(f"{b['a_px'][0]:g}-{b['a_px'][1]:g}".replace("-inf", "+") for b in bins)
        print(f"\nThe merge by handoff size: F1 (P / R) over all sizes, then F1 by size (a px)\n"
              f"| handoff px | all | {heads} |\n|---|---|" + "---|" * len(bins))
        for row in result["by_handoff"]:
            cells = " | ".join(f"{b['f1']:.2f}" for b in row["by_size"])
            print(f"| {row['handoff_px']:.1f} | {row['f1']:.3f} ({row['precision']:.3f} / {row['recall']:.3f}) | "
                  f"{cells} |")
    if args.sweep is not None:
        print("\nEach level in its own size window (semi-major axis, px of the full image), F1 (precision) by threshold")
        heads = " | ".join(f"{t:.2f}" for t in sorted(args.sweep))
        print(f"| level | a px | labels | {heads} |\n|---|---|---|" + "---|" * len(args.sweep))
        for row in result["window_sweep"]:
            lo, hi = row["a_px"]
            cells = " | ".join(f"{c['f1']:.2f} ({c['precision']:.2f})" for c in row["sweep"])
            print(f"| 1/{2 ** row['level']} | {lo:g}-{hi:g} | {row['labels']} | {cells} |".replace("-inf", "+"))
    atomic_write_json(args.json, result)
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
