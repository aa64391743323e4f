"""Benchmark of ``catalogue build`` (synthetic, full Moon) and of the visibility query.

Usage::

    python benchmarks/bench_catalogue.py [--out-dir DIR (default: $TMPDIR/stella_bench_catalogue)] [--queries 300]
                                         [--plots] [--robbins-like]

Each stage runs in its own process so that its peak memory (``ru_maxrss``) is its own:

* ``build``: the synthetic global catalogue (D >= 1 km, ~1.3 million craters) with the
  rim-height correction, through :func:`catalogue_tools.build.build_catalogue`;
* ``query``: :meth:`CatalogueIndex.visible_subcatalogue` from poses of the paper's mission
  (polar orbit at 100 km, 40 deg forward-looking, 1024 x 1024 px camera with a 60 deg FOV,
  sigma_pos 11 km, sigma_att 0.02 deg);
* ``robbins`` (with ``--robbins-like``): writes a 1.3-million-row CSV in the exact Robbins schema
  (~240 MB, from the synthetic world) and times its streaming ingestion.

Results are printed and written to ``DIR/bench_catalogue.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 ** 2  # Linux: kB


def stage_build(out_dir: Path) -> dict:
    from catalogue_tools.build import BuildConfig, build_catalogue

    start = time.perf_counter()
    meta = build_catalogue(BuildConfig(source="synthetic", out=str(out_dir / "catalogue.parquet"), seed=0),
                           progress=False)
    return {"build_s": time.perf_counter() - start, "peak_rss_gb": peak_rss_gb(),
            "n_craters": meta["counts"]["n_craters"], "timings_s": meta["timings_s"]}


def stage_query(out_dir: Path, n_queries: int) -> dict:
    from catalogue_tools.index import CatalogueIndex
    from catalogue_tools.schema import load_catalogue
    from stella.geometry import MOON_RADIUS_M, Camera, nominal_attitude

    table = load_catalogue(out_dir / "catalogue.parquet")
    start = time.perf_counter()
    index = CatalogueIndex(table)
    index_s = time.perf_counter() - start
    camera = Camera.from_fov(1024, 1024, 60.0)
    rng = np.random.default_rng(0)
    times, sizes = [], []
    for _ in range(n_queries):
        # A polar orbit (node drawn at random), 100 km altitude, forward-looking 40 deg off nadir.
        node, u = rng.uniform(0, 2 * np.pi, 2)
        plane_x = np.array([math.cos(node), math.sin(node), 0.0])
        plane_y = np.array([0.0, 0.0, 1.0])
        up = math.cos(u) * plane_x + math.sin(u) * plane_y
        along = -math.sin(u) * plane_x + math.cos(u) * plane_y
        position = (MOON_RADIUS_M + 100e3) * up
        R = nominal_attitude(position, along, math.radians(40.0))
        t0 = time.perf_counter()
        rows = index.visible_subcatalogue(position, R, camera, sigma_pos_m=11000.0, sigma_att_deg=0.02)
        times.append(time.perf_counter() - t0)
        sizes.append(rows.size)
    ms = 1e3 * np.array(times)
    return {"index_build_s": index_s, "n_queries": n_queries, "query_median_ms": float(np.median(ms)),
            "query_p95_ms": float(np.percentile(ms, 95)), "query_max_ms": float(ms.max()),
            "subcatalogue_median": float(np.median(sizes)), "subcatalogue_p95": float(np.percentile(sizes, 95)),
            "peak_rss_gb": peak_rss_gb()}


def stage_write_robbins_like(out_dir: Path) -> dict:
    """A CSV in the exact Robbins schema (longitudes 0-360, km full axes) from the synthetic world."""
    from catalogue_tools.robbins import ROBBINS_COLUMNS
    from catalogue_tools.schema import load_catalogue

    table = load_catalogue(out_dir / "catalogue.parquet")
    n = table.num_rows
    lat, lon = table["lat_deg"].to_numpy(), np.mod(table["lon_deg"].to_numpy(), 360.0)
    major, minor = table["a_m"].to_numpy() / 500.0, table["b_m"].to_numpy() / 500.0
    angle = np.degrees(table["theta_rad"].to_numpy())
    diam = np.sqrt(major * minor)
    path = out_dir / "robbins_like.csv"
    rng = np.random.default_rng(1)
    with open(path, "w", encoding="utf-8") as handle:
        handle.write(",".join(ROBBINS_COLUMNS) + "\n")
        for start in range(0, n, 100_000):
            sl = slice(start, start + 100_000)
            k = np.arange(sl.start, min(n, sl.stop))
            sd = rng.random(k.size) * 0.1
            cols = [np.char.add("00-1-", np.char.zfill(k.astype(str), 6)),
                    *[np.char.mod("%.5f", v) for v in (lat[sl], lon[sl], lat[sl], lon[sl], diam[sl], sd, major[sl],
                                                        minor[sl], np.sqrt(1 - (minor[sl] / major[sl]) ** 2),
                                                        major[sl] / minor[sl], angle[sl])],
                    *[np.char.mod("%.4f", sd) for _ in range(7)],
                    np.char.mod("%.3f", 0.5 + 0.5 * rng.random(k.size)), (20 + k % 100).astype(str)]
            handle.write("\n".join(",".join(row) for row in zip(*cols)) + "\n")
    return {"csv_bytes": path.stat().st_size, "csv_rows": n}


def stage_robbins(out_dir: Path) -> dict:
    from catalogue_tools.build import BuildConfig, build_catalogue

    start = time.perf_counter()
    meta = build_catalogue(BuildConfig(source="robbins", out=str(out_dir / "robbins_like.parquet"),
                                       robbins_csv=str(out_dir / "robbins_like.csv")), progress=False)
    return {"robbins_build_s": time.perf_counter() - start, "peak_rss_gb": peak_rss_gb(),
            "n_craters": meta["counts"]["n_craters"], "timings_s": meta["timings_s"]}


def stage_plots(out_dir: Path, img_dir: Path) -> dict:
    from catalogue_tools.dem import Terrain
    from catalogue_tools.plots import plot_density_map, plot_size_frequency, plot_terrain_patch
    from catalogue_tools.schema import load_catalogue

    table = load_catalogue(out_dir / "catalogue.parquet")
    files = [plot_size_frequency(table, img_dir / "catalogue_sfd.png"),
             plot_density_map(table, img_dir / "catalogue_density_map.png")]
    terrain = Terrain.from_catalogue(out_dir / "catalogue.parquet", interpolation="bicubic")
    files.append(plot_terrain_patch(terrain, -10.0, 20.0, 1.5, img_dir / "catalogue_terrain.png"))
    return {"plots": [str(f) for f in files]}


def run_stage(name: str, args: argparse.Namespace) -> dict:
    command = [sys.executable, __file__, "--stage", name, "--out-dir", str(args.out_dir),
               "--queries", str(args.queries), "--img-dir", str(args.img_dir)]
    done = subprocess.run(command, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise SystemExit(f"stage {name} failed:\n{done.stderr}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out-dir", type=Path, default=Path(tempfile.gettempdir()) / "stella_bench_catalogue")
    parser.add_argument("--img-dir", type=Path, default=Path(__file__).resolve().parents[1] / "docs" / "img")
    parser.add_argument("--queries", type=int, default=300)
    parser.add_argument("--plots", action="store_true", help="also write the README figures to --img-dir")
    parser.add_argument("--robbins-like", action="store_true", help="also time ingestion of a Robbins-schema CSV")
    parser.add_argument("--stage", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    args.out_dir.mkdir(parents=True, exist_ok=True)
    stages = {"build": lambda: stage_build(args.out_dir), "query": lambda: stage_query(args.out_dir, args.queries),
              "write_robbins_like": lambda: stage_write_robbins_like(args.out_dir),
              "robbins": lambda: stage_robbins(args.out_dir), "plots": lambda: stage_plots(args.out_dir, args.img_dir)}
    if args.stage:
        print(json.dumps(stages[args.stage]()))
        return
    names = ["build", "query"] + (["write_robbins_like", "robbins"] if args.robbins_like else []) + \
        (["plots"] if args.plots else [])
    results = {}
    for name in names:
        results[name] = run_stage(name, args)
        print(f"{name}: {json.dumps(results[name])}", flush=True)
    (args.out_dir / "bench_catalogue.json").write_text(json.dumps(results, indent=2) + "\n")
    build, query = results["build"], results["query"]
    print(f"synthetic build: {build['n_craters']} craters in {build['build_s']:.1f} s, peak {build['peak_rss_gb']:.2f} GB")
    print(f"visibility query: median {query['query_median_ms']:.2f} ms, p95 {query['query_p95_ms']:.2f} ms "
          f"over {query['n_queries']} queries (sub-catalogue median {query['subcatalogue_median']:.0f} craters)")
    if "robbins" in results:
        print(f"Robbins-schema CSV ({results['write_robbins_like']['csv_bytes'] / 1e6:.0f} MB): "
              f"{results['robbins']['robbins_build_s']:.1f} s, peak {results['robbins']['peak_rss_gb']:.2f} GB")


if __name__ == "__main__":
    main()
