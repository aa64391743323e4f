"""Benchmark of a crater-detector checkpoint (issue: ``train cda``), beside the paper's Table 3.

Two test sets the detector never trained on, rendered here (cached in ``--out-dir``):

* ``cresent_plus_test``: CRESENT+-like poses (``configs/cresent_plus.yaml``) from another pose
  seed, over another synthetic Moon (another catalogue seed);
* ``cresent365_test``: the first kept poses of the CRESENT-365 orbit (Sun up to 90 deg from the
  zenith at the boresight), over the embedded world.

For each: precision, recall, F1, detections and true positives per image at the checkpoint's
threshold (one-to-one matching at mask IoU > 0.5), F1 by solar-angle bin, recall by label contrast
and size (which labels it misses: the faint or the plain ones), F1 on the plainly shown labels
alone, CPU inference time per image on one core, and what its detections give ``stella locate``
(images posed, median position error), through ``stella evaluate``. Prints a table and writes JSON.

    python benchmarks/bench_cda.py --checkpoint checkpoints/cda_cpu.pt --images 40

``--contrast-gallery PNG`` draws the CRESENT+-like set's labels by contrast bin (which ones the
renders plainly show). ``--world moon`` renders both sets in the moon world; ``--set KEY=VALUE``
(repeatable) overrides their dataset config further, e.g. ``--set catalogue.synthetic.crest_rims=true`` (docs/world.md, "Rim crests"),
in a cache folder of its own.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def build(name: str, out_dir: Path, images: int, workers: int, world: str = "legacy",
          sets: tuple[str, ...] = ()) -> Path:
    from datagen.dataset import build_dataset, load_dataset_config, world_overrides

    folder = out_dir / (name if world == "legacy" else f"{name}_{world}")
    if sets:  # a world of its own (e.g. catalogue.synthetic.crest_rims=true): a folder of its own
        folder = folder.with_name(folder.name + "_" + hashlib.sha256("\n".join(sets).encode()).hexdigest()[:8])
    if (folder / "manifest.json").is_file() and (folder / "annotations.json").is_file():
        return folder
    if name == "cresent_plus_test":
        config_path = ROOT / "configs" / "cresent_plus.yaml"
        overrides = ["seed=7", "catalogue.synthetic.seed=1", f"limit={images}"]
    else:
        config_path = ROOT / "configs" / "cresent365_dataset.yaml"
        overrides = [f"limit={images}"]
    config = load_dataset_config(config_path, overrides + world_overrides(world) + list(sets))
    build_dataset(config, folder, workers=workers, config_path=config_path)
    return folder


def run(checkpoint: Path, out_dir: Path, images: int, workers: int, world: str = "legacy",
        sets: tuple[str, ...] = (), evaluate_sets: tuple[str, ...] = ()) -> dict:
    import torch

    from stella.evaluate import evaluate, load_evaluate_config
    from stella.io import read_json
    from training.evaluation import PAPER_TABLE3

    torch.set_num_threads(1)
    results = {"checkpoint": str(checkpoint), "images_per_set": images, "world": world, "dataset_sets": list(sets),
               "evaluate_sets": list(evaluate_sets), "sets": {}}
    config = load_evaluate_config(None, list(evaluate_sets))  # a bad --eval-set fails before any rendering
    for name, paper in (("cresent_plus_test", "CRESENT+"), ("cresent365_test", "CRESENT-365")):
        folder = build(name, out_dir, images, workers, world, sets)
        started = time.perf_counter()
        run_dir = out_dir / f"eval_{folder.name}_{checkpoint.stem}"
        evaluation = evaluate(run_dir, str(checkpoint), config, dataset_dir=folder, workers=workers, progress=True,
                              echo=print)
        cda = read_json(run_dir / "cda_metrics.json")
        core = evaluation.metrics["core"]
        results["sets"][name] = {
            "dataset": str(folder), "paper_table3": PAPER_TABLE3[paper], "table3": cda["table3"],
            "threshold": cda["threshold"], "by_solar_angle": cda["by_solar_angle"],
            "recall_by_size": cda["recall_by_size"], "recall_by_contrast": cda.get("recall_by_contrast"),
            "f1_by_visibility": cda.get("f1_by_visibility"),
            "ellipse_quality": cda.get("ellipse_quality"),
            "inference_s_per_image_1_thread": cda["seconds_per_image"],
            "posed_fraction": core["fraction_with_pose"], "images": core["images"],
            "position_error_median_m": core["position_error_m"]["median"],
            "position_error_mean_m": core["position_error_m"]["mean"],
            "od_mean_m": evaluation.metrics.get("od", {}).get("position_error_m", {}).get("mean"),
            "wall_s": time.perf_counter() - started,
        }
    return results


#: The gallery's crater sizes (label semi-major axis, px): large enough to see a rim at a glance,
#: small enough for the whole crater and its surroundings in a 100 px crop.
GALLERY_A_PX = (12.0, 20.0)
GALLERY_CROP_PX = 100


def gallery_labels(labels: dict, edges, per_bin: int, a_range=GALLERY_A_PX, size_px=(1024, 1024),
                   crop_px: int = GALLERY_CROP_PX, seed: int = 0) -> list[np.ndarray]:
    """Row indices of ``labels`` (``gt_ellipses.parquet`` columns) to show, per contrast bin of ``edges``:
    up to ``per_bin`` labels of semi-major axis in ``a_range`` whose crop lies inside the image
    (``size_px``: height, width), drawn
    without replacement by ``seed`` (sorted, so a bin's pick does not depend on the order of the rows)."""
    rng = np.random.default_rng(seed)
    a, c = np.asarray(labels["a_px"], dtype=float), np.asarray(labels["contrast"], dtype=float)
    x, y = np.asarray(labels["x_px"], dtype=float), np.asarray(labels["y_px"], dtype=float)
    half = crop_px / 2
    inside = (x >= half) & (x < size_px[1] - half) & (y >= half) & (y < size_px[0] - half)
    picks = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        rows = np.flatnonzero(inside & (a >= a_range[0]) & (a < a_range[1]) & (c >= lo) & (c < hi))
        picks.append(np.sort(rng.choice(rows, min(per_bin, rows.size), replace=False)) if rows.size else rows)
    return picks


def write_contrast_gallery(dataset_dir: Path, out: Path, per_bin: int = 6, seed: int = 0) -> Path:
    """A picture of the test set's labels by contrast bin (rows), each crater twice: as rendered and with
    its label drawn. Shows which labels an image plainly shows (``training.evaluation.CONTRAST_BINS``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pyarrow.parquet as pq

    from training.data import read_grey_image
    from training.evaluation import CONTRAST_BINS
    from training.tensorboard import draw_ellipses

    labels = pq.read_table(dataset_dir / "gt_ellipses.parquet").to_pydict()
    camera = json.loads((dataset_dir / "camera.json").read_text())
    picks = gallery_labels(labels, CONTRAST_BINS, per_bin, size_px=(int(camera["height_px"]), int(camera["width_px"])),
                           seed=seed)
    fig, axes = plt.subplots(len(picks), 2 * per_bin, figsize=(2 * per_bin * 1.1, len(picks) * 1.25), squeeze=False)
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
    half = GALLERY_CROP_PX // 2
    for i, rows in enumerate(picks):
        lo, hi = CONTRAST_BINS[i], CONTRAST_BINS[i + 1]
        axes[i, 0].set_ylabel(f">= {lo:g}" if np.isinf(hi) else f"{lo:g}-{hi:g}", fontsize=9)
        for k, r in enumerate(int(r) for r in rows):
            image = read_grey_image(dataset_dir / "images" / f"{int(labels['image_id'][r]):06d}.png")
            x, y = int(round(labels["x_px"][r])), int(round(labels["y_px"][r]))
            crop = np.ascontiguousarray(image[y - half:y + half, x - half:x + half])
            drawn = np.repeat(crop[:, :, None], 3, axis=2)
            label = [labels[key][r] for key in ("x_px", "y_px", "a_px", "b_px", "theta_rad")]
            draw_ellipses(drawn, np.array(label) - [x - half, y - half, 0.0, 0.0, 0.0], (0, 255, 0))
            axes[i, 2 * k].imshow(crop, cmap="gray", vmin=0, vmax=255)
            axes[i, 2 * k + 1].imshow(drawn)
    fig.suptitle(f"labels of {GALLERY_A_PX[0]:g}-{GALLERY_A_PX[1]:g} px semi-major axis by contrast (rows): "
                 f"as rendered, and with the label", fontsize=10)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


def print_table(results: dict) -> None:
    from training.evaluation import format_f1_by_visibility, format_recall_by_contrast

    print(f"{'set':<20} {'P':>6} {'R':>6} {'F1':>6} {'det/img':>8} {'TP/img':>7} {'thr':>5} {'s/img':>6} "
          f"{'posed %':>8} {'pos med m':>10}")
    for name, r in results["sets"].items():
        t, p = r["table3"], r["paper_table3"]
        print(f"{name:<20} {t['precision']:6.3f} {t['recall']:6.3f} {t['f1']:6.3f} {t['detections_per_image']:8.2f} "
              f"{t['true_positives_per_image']:7.2f} {r['threshold']:5.2f} {r['inference_s_per_image_1_thread']:6.2f} "
              f"{100 * r['posed_fraction']:8.1f} {r['position_error_median_m'] or float('nan'):10.1f}")
        print(f"{'  paper':<20} {p['precision']:6.3f} {p['recall']:6.3f} {p['f1']:6.3f} "
              f"{p['detections_per_image']:8.2f} {p['true_positives_per_image']:7.2f}")
        bins = ", ".join(f"{b['solar_angle_deg'][0]:.0f}-{b['solar_angle_deg'][1]:.0f} deg: F1 {b['f1']:.2f} "
                         f"({b['images']} img)" for b in r["by_solar_angle"])
        print(f"  F1 by solar angle: {bins}")
        if r.get("recall_by_contrast"):
            print("  " + format_recall_by_contrast(r["recall_by_contrast"]))
        if r.get("f1_by_visibility"):
            print("  " + format_f1_by_visibility(r["f1_by_visibility"]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=ROOT / "checkpoints" / "cda_cpu.pt")
    parser.add_argument("--images", type=int, default=40, help="images per test set")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out-dir", type=Path, default=Path("/tmp/bench_cda"))
    parser.add_argument("--world", choices=("legacy", "moon"), default="legacy",
                        help="render and label the test sets in this world (docs/world.md)")
    parser.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                        help="a dataset-config override for both test sets (repeatable), e.g. "
                             "catalogue.synthetic.crest_rims=true")
    parser.add_argument("--eval-set", dest="evaluate_sets", action="append", default=[], metavar="KEY=VALUE",
                        help="a stella evaluate config override for both runs (repeatable), e.g. "
                             "locate.identify.completeness_margin=1.06 (default: stella evaluate's defaults)")
    parser.add_argument("--json", type=Path, default=ROOT / "benchmarks" / "results" / "cda.json")
    parser.add_argument("--contrast-gallery", type=Path, default=None, metavar="PNG",
                        help="also draw the CRESENT+-like set's labels by contrast bin into this picture")
    args = parser.parse_args()
    results = run(args.checkpoint, args.out_dir, args.images, args.workers, args.world, tuple(args.sets),
                  tuple(args.evaluate_sets))
    if args.contrast_gallery is not None:
        folder = build("cresent_plus_test", args.out_dir, args.images, args.workers, args.world, tuple(args.sets))
        print(f"wrote {write_contrast_gallery(folder, args.contrast_gallery)}")
    print_table(results)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
