"""Benchmark: vectorised projection of many catalogue craters into one camera.

Target (issue: foundation): 100,000 craters in under 0.2 s on the 2-core development machine.
Prints a table and writes ``benchmarks/results/geometry.json``.

    python benchmarks/bench_geometry.py [--craters 100000] [--repeats 7]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from stella.geometry import MOON_RADIUS_M, Camera, make_scene, project_craters


def random_catalogue(n: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """``n`` craters spread uniformly over the sphere, 1-50 km in diameter."""
    v = rng.normal(size=(n, 3))
    centres = MOON_RADIUS_M * v / np.linalg.norm(v, axis=1, keepdims=True)
    a = np.exp(rng.uniform(np.log(500.0), np.log(25_000.0), n))
    b = a * rng.uniform(0.8, 1.0, n)
    theta = rng.uniform(0.0, np.pi, n)
    return centres, a, b, theta


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--craters", type=int, default=100_000)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "geometry.json")
    args = parser.parse_args()

    rng = np.random.default_rng(0)
    scene = make_scene(seed=0, off_nadir_deg=40.0, camera=Camera.from_fov(1024, 1024, 60.0))
    centres, a, b, theta = random_catalogue(args.craters, rng)
    project_craters(centres[:10], a[:10], b[:10], theta[:10], scene.position_moon, scene.R_moon_from_cam, scene.camera)
    times = []
    for _ in range(args.repeats):
        start = time.perf_counter()
        result = project_craters(centres, a, b, theta, scene.position_moon, scene.R_moon_from_cam, scene.camera)
        times.append(time.perf_counter() - start)
    times = np.array(times)
    row = {
        "craters": args.craters,
        "repeats": args.repeats,
        "median_s": float(np.median(times)),
        "min_s": float(times.min()),
        "max_s": float(times.max()),
        "visible": int(result.visible.sum()),
        "target_s": 0.2,
        "meets_target": bool(np.median(times) < 0.2),
    }
    print(f"{'craters':>10} {'median s':>10} {'min s':>8} {'max s':>8} {'visible':>8} {'target s':>9} {'ok':>4}")
    print(f"{row['craters']:>10d} {row['median_s']:>10.4f} {row['min_s']:>8.4f} {row['max_s']:>8.4f} "
          f"{row['visible']:>8d} {row['target_s']:>9.2f} {'yes' if row['meets_target'] else 'no':>4}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(row, indent=2) + "\n")


if __name__ == "__main__":
    main()
