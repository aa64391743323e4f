"""Detector inference time per image on one CPU core, as ``stella detect`` runs it, old path against new.

For each image: the network, the mask head on the detections kept at the checkpoint's threshold
and the ellipse fits (``stella detect``'s work between reading an image and writing its rows).
Two paths, on the same images and in the same run, alternating image by image:

- ``stock``: the checkpoint's network as stored (a batch norm after every backbone convolution),
  every box scoring at least ``model.box_score_thresh`` (0.05) through the mask head, the
  threshold applied afterwards: ``stella detect`` before issue 22's speed-up;
- ``fast``: the batch norms folded into the convolutions (``training.model.fold_batchnorm``) and
  the boxes below the threshold dropped before the mask head (``predict(..., min_score=)``),
  what ``stella detect`` runs now.

Both give the same detections (the table says, per image, whether every ellipse agrees to 0.01 px:
the folded network's float rounding moves a mask's 0.5 level by up to ~0.003 px). The target
of the issue "A crater detector that sees real craters" is 2 s per 1024 x 1024 image on one core.

Run: ``python benchmarks/bench_detect.py --checkpoint checkpoints/cda_cpu_moon.pt --images DIR
[--limit 10]``; prints a table and writes ``benchmarks/results/detect.json``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from stella.detect import images_of_folder  # noqa: E402
from stella.errors import InputError  # noqa: E402
from stella.io import atomic_write_json  # noqa: E402
from training.checkpoint import image_offsets, load_detector  # noqa: E402
from training.data import load_image  # noqa: E402
from training.inference import predict, prediction_to_ellipses  # noqa: E402


def _run(model, image: np.ndarray, threshold: float, fast: bool, bias: np.ndarray) -> tuple[float, np.ndarray]:
    started = time.perf_counter()
    if fast:
        prediction = predict(model, [image], min_score=threshold)[0]
    else:
        prediction = predict(model, [image])[0].above(threshold)
    ellipses, _ = prediction_to_ellipses(prediction, bias)
    return time.perf_counter() - started, ellipses


def _same_set(first: np.ndarray, second: np.ndarray, tol: float = 1e-2) -> bool:
    """Whether two sets of ellipses are equal to ``tol`` (order aside: near-equal scores may swap places)."""
    if first.shape != second.shape:
        return False
    if not first.size:
        return True
    distance, _ = cKDTree(second).query(first, p=np.inf)
    return bool(np.all(distance <= tol))


def run(checkpoint: Path, folder: Path, limit: int) -> dict:
    torch.set_num_threads(1)
    stock, ckpt = load_detector(checkpoint, fold=False)
    fast, _ = load_detector(checkpoint)
    threshold = float(ckpt["threshold"])
    bias = np.asarray(image_offsets(ckpt, None), dtype=float)
    items = images_of_folder(folder)[:limit]
    if not items:
        raise InputError(f"--images, {str(folder)!r}: no images found")
    rows = []
    for image_id, path in items:
        image = load_image(path)
        if not rows:  # warm-up: the first call of each network allocates its buffers
            _run(stock, image, threshold, False, bias)
            _run(fast, image, threshold, True, bias)
        t_stock, e_stock = _run(stock, image, threshold, False, bias)
        t_fast, e_fast = _run(fast, image, threshold, True, bias)
        same = _same_set(e_stock, e_fast)
        rows.append({"image": path.name, "size_px": list(image.shape), "detections": int(e_fast.shape[0]),
                     "stock_s": t_stock, "fast_s": t_fast, "same_detections": same})
    stock_s = np.array([r["stock_s"] for r in rows])
    fast_s = np.array([r["fast_s"] for r in rows])
    return {"checkpoint": str(checkpoint), "images": str(folder), "threshold": threshold, "threads": 1,
            "per_image": rows,
            "stock_s_median": float(np.median(stock_s)), "fast_s_median": float(np.median(fast_s)),
            "stock_s_mean": float(stock_s.mean()), "fast_s_mean": float(fast_s.mean()),
            "same_detections": int(sum(r["same_detections"] for r in rows)), "count": len(rows)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=ROOT / "checkpoints" / "cda_cpu_moon.pt")
    parser.add_argument("--images", type=Path, required=True, help="A folder of images (e.g. a dataset's images/).")
    parser.add_argument("--limit", type=int, default=10, help="At most this many images.")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "detect.json")
    args = parser.parse_args(argv)
    try:
        result = run(args.checkpoint, args.images, args.limit)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"{'image':<16}{'size':>11}{'det':>6}{'stock s':>9}{'fast s':>8}  same")
    for r in result["per_image"]:
        print(f"{r['image']:<16}{r['size_px'][1]:>5}x{r['size_px'][0]:<5}{r['detections']:>6}"
              f"{r['stock_s']:>9.2f}{r['fast_s']:>8.2f}  {'yes' if r['same_detections'] else 'NO'}")
    print(f"median s/image on 1 thread: stock {result['stock_s_median']:.2f}, fast {result['fast_s_median']:.2f} "
          f"({result['same_detections']}/{result['count']} images with the same detections)")
    atomic_write_json(args.out, result)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
