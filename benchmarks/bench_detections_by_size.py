"""How many of an evaluation run's detections are labelled craters, by size (``stella evaluate`` runs).

For each run folder, every detection of ``RUN/detections.parquet`` is paired with the labelled
crater of its image (``DATASET/gt_ellipses.parquet``, catalogue and background craters alike)
whose centre is nearest in units of that crater's semi-major axis; it counts as that crater when
the centre lies within ``--tolerance`` semi-major axes and the semi-major axes differ by less
than ``--tolerance`` of the label's. Printed per semi-major-axis bin: detections per image, the
share that are labelled craters, the share that are catalogue craters, and the median and 90th
percentile of the centre error (px) and of ``a / a_label - 1`` of the matched ones; JSON beside.
A detection may pair with a crater another detection pairs with too (no one-to-one step): this
says how a detector's craters of each size look, not its precision. Last, per run, how its
``core`` poses ended (``RUN/estimates.parquet``: images posed, each failure status) and which
images it poses that the first run does not (gained) and the reverse (lost).

    python benchmarks/bench_detections_by_size.py --dataset runs/week_s4/dataset \\
        --run runs/week_s4 --run runs/week_pyr4 [--out benchmarks/results/detections_by_size_week.json]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from stella.io import atomic_write_json  # noqa: E402

#: Semi-major-axis bins (px): the pyramid's size windows (training.tiles.PYRAMID_HANDOFF_PX = 11.3 px).
SIZE_BINS_PX = (0.0, 5.66, 11.3, 22.6, 45.3, np.inf)


def _columns(path: Path, names: tuple[str, ...]) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise SystemExit(f"error: {path}: file not found")
    table = pq.read_table(path)
    missing = [n for n in names if n not in table.column_names]
    if missing:
        raise SystemExit(f"error: {path}: column '{missing[0]}' missing")
    return {n: table.column(n).to_numpy() for n in names}


def pair_detections(detections: dict[str, np.ndarray], labels: dict[str, np.ndarray],
                    tolerance: float) -> np.ndarray:
    """One row per detection: ``[a_px, is_label, is_catalogue, centre_error_px, a_rel_error]`` (NaN errors
    where it is no label)."""
    rows = []
    by_image = {int(i): np.flatnonzero(labels["image_id"] == i) for i in np.unique(labels["image_id"])}
    for image_id in np.unique(detections["image_id"]):
        det = np.flatnonzero(detections["image_id"] == image_id)
        lab = by_image.get(int(image_id), np.zeros(0, dtype=int))
        for d in det:
            x, y, a = detections["x_px"][d], detections["y_px"][d], detections["a_px"][d]
            if not len(lab):
                rows.append((a, 0.0, 0.0, np.nan, np.nan))
                continue
            distance = np.hypot(labels["x_px"][lab] - x, labels["y_px"][lab] - y)
            j = int(np.argmin(distance / np.maximum(labels["a_px"][lab], 1e-9)))
            a_label = labels["a_px"][lab][j]
            rel = a / a_label - 1.0
            hit = distance[j] < tolerance * a_label and abs(rel) < tolerance
            rows.append((a, float(hit), float(hit and bool(labels["in_catalogue"][lab][j])),
                         distance[j] if hit else np.nan, rel if hit else np.nan))
    return np.asarray(rows, dtype=float).reshape(-1, 5)


def by_size(rows: np.ndarray, n_images: int) -> list[dict]:
    """The per-bin summary of :func:`pair_detections` rows."""
    out = []
    for lo, hi in zip(SIZE_BINS_PX[:-1], SIZE_BINS_PX[1:]):
        sel = (rows[:, 0] >= lo) & (rows[:, 0] < hi)
        n = int(sel.sum())
        hit = sel & (rows[:, 1] > 0)
        entry = {"a_px": [lo, hi], "detections": n, "per_image": n / max(n_images, 1),
                 "labelled": float(rows[sel, 1].mean()) if n else None,
                 "catalogue": float(rows[sel, 2].mean()) if n else None}
        if hit.any():
            entry.update(centre_error_px_median=float(np.median(rows[hit, 3])),
                         centre_error_px_p90=float(np.percentile(rows[hit, 3], 90)),
                         a_rel_error_median=float(np.median(rows[hit, 4])),
                         a_rel_error_abs_p90=float(np.percentile(np.abs(rows[hit, 4]), 90)))
        out.append(entry)
    return out


def core_outcomes(runs: list[Path]) -> list[dict]:
    """Per run: its ``core`` rows' status counts, and the images posed against the first run's."""
    posed_by_run, out = [], []
    for run in runs:
        rows = _columns(run / "estimates.parquet", ("image_id", "method", "status"))
        core = rows["method"] == "core"
        statuses, counts = np.unique(rows["status"][core].astype(str), return_counts=True)
        posed_by_run.append(set(rows["image_id"][core & (rows["status"] == "ok")].tolist()))
        out.append({"run": str(run), "images": int(core.sum()), "status": dict(zip(statuses.tolist(), counts.tolist())),
                    "posed": len(posed_by_run[-1]), "lost": len(posed_by_run[0] - posed_by_run[-1]),
                    "gained": len(posed_by_run[-1] - posed_by_run[0])})
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, required=True, help="the dataset folder of the runs")
    parser.add_argument("--run", type=Path, action="append", required=True, help="a stella evaluate run folder")
    parser.add_argument("--tolerance", type=float, default=0.25)
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "detections_by_size.json")
    args = parser.parse_args()
    labels = _columns(args.dataset / "gt_ellipses.parquet", ("image_id", "x_px", "y_px", "a_px", "in_catalogue"))
    n_images = len(np.unique(labels["image_id"]))
    result = {"dataset": str(args.dataset), "tolerance": args.tolerance, "runs": {}}
    for run in args.run:
        detections = _columns(run / "detections.parquet", ("image_id", "x_px", "y_px", "a_px"))
        table = by_size(pair_detections(detections, labels, args.tolerance), n_images)
        result["runs"][str(run)] = table
        print(f"{run}  ({n_images} labelled images)")
        print("  a px           det/img  labelled  catalogue  centre err med / p90 px  a rel err med / |p90|")
        for e in table:
            lo, hi = e["a_px"]
            if not e["detections"]:
                continue
            errors = (f"{e['centre_error_px_median']:6.2f} / {e['centre_error_px_p90']:5.2f}"
                      f"             {e['a_rel_error_median']:+.3f} / {e['a_rel_error_abs_p90']:.3f}"
                      if "centre_error_px_median" in e else "")
            print(f"  {lo:5.1f}-{hi:<7.1f} {e['per_image']:9.2f}  {e['labelled']:8.2f}  {e['catalogue']:9.2f}  {errors}")
    result["core_outcomes"] = core_outcomes(args.run)
    print(f"\ncore poses, against {args.run[0]}\n  run  posed  lost  gained  statuses")
    for row in result["core_outcomes"]:
        statuses = ", ".join(f"{k} {v}" for k, v in sorted(row["status"].items()))
        print(f"  {row['run']}  {row['posed']}/{row['images']}  {row['lost']}  {row['gained']}  {statuses}")
    atomic_write_json(args.out, result)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
