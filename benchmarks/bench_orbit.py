"""Benchmark ``datagen orbit`` on the CRESENT-365 year (26,280 epochs); target < 30 s.

Run: ``python benchmarks/bench_orbit.py [--config configs/cresent365.yaml] [--repeat 3]``.
Prints the time of each stage (best of ``--repeat``) and the whole run with files written, and
writes them to ``benchmarks/results/orbit.json``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from datagen.config import load_orbit_config
from datagen.orbit import generate_orbit_poses, initial_state_orbit_inertial, orbit_counts, run_orbit, schedule_et
from stella.geometry import nominal_attitude, propagate_two_body
from stella.io.spice import kernel_pool

REPO = Path(__file__).resolve().parents[1]


def best_of(repeat: int, function) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=str(REPO / "configs" / "cresent365.yaml"))
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "orbit.json")
    args = parser.parse_args()
    config = load_orbit_config(args.config)

    def load_and_clear() -> None:
        with kernel_pool():
            pass

    load_s = best_of(args.repeat, load_and_clear)
    with kernel_pool() as pool:
        et = schedule_et(config, pool)
        r0, v0 = initial_state_orbit_inertial(config, pool, float(et[0]))
        r, v = propagate_two_body(r0, v0, et - et[0], pool.moon_gm_m3_s2)
        stages = {
            "propagate_two_body": best_of(args.repeat, lambda: propagate_two_body(r0, v0, et - et[0], pool.moon_gm_m3_s2)),
            "sxform (state to MOON_FIXED)": best_of(args.repeat, lambda: pool.orbit_inertial_from_moon_fixed_state(et, float(et[0]))),
            "sun_direction": best_of(args.repeat, lambda: pool.sun_direction(et)),
            "et_to_utc": best_of(args.repeat, lambda: pool.et_to_utc(et)),
            "nominal_attitude": best_of(args.repeat, lambda: nominal_attitude(r, v, np.full(et.size, 0.7))),
            "generate_orbit_poses (all)": best_of(args.repeat, lambda: generate_orbit_poses(config, pool)),
        }
        counts = orbit_counts(generate_orbit_poses(config, pool))
    with tempfile.TemporaryDirectory() as folder:
        stages["run_orbit (with files)"] = best_of(args.repeat, lambda: run_orbit(config, folder, progress=False))
    print(f"{et.size} epochs, {counts['kept']} kept")
    print(f"  {'kernel_pool load + clear':32s} {load_s:7.3f} s")
    for name, seconds in stages.items():
        print(f"  {name:32s} {seconds:7.3f} s")
    result = {"epochs": int(et.size), "counts": counts, "kernel_pool_load_s": load_s, "stages_s": stages,
              "target_s": 30.0, "meets_target": stages["run_orbit (with files)"] < 30.0}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2, default=float) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
