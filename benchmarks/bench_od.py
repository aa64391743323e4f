"""Benchmark of ``stella od`` on the CRESENT-365 orbit (issue 7).

Truth: the CRESENT-365 orbit (a = 1837.7 km, e = 3.8e-4, i = 90 deg, RAAN = 227 deg, argp = 295 deg,
nu = 91 deg in ORBIT_INERTIAL at 2025-02-20T00:00:00 UTC, one epoch every 1200 s for 365 days,
mu = 4902.800066e9 m^3/s^2 of DE421), propagated with ``stella.geometry.kepler`` and rotated to
MOON_FIXED (IAU_MOON) with ``stella.io.spice``. Fixes: a random subset of the epochs with isotropic
Gaussian noise of ``noise`` m *per axis* (3-D RMS sqrt(3) times larger) and a fraction of outliers
displaced by 10 km in a random direction, written as ``estimates.parquet`` (method core-6; the
other epochs have status ``no-pose``) next to ``poses.parquet`` (with the true positions, which
``stella od`` must ignore). Each fix carries ``sigma_pos_m`` = sqrt(3) x its per-axis noise (the
3-D RMS, as ``stella locate`` writes it), which ``stella od`` uses as a weight (issue 14). The
``mixed`` variants draw each fix's noise from 100 / 300 / 1000 m per axis: weighted by its sigma,
unweighted (``weight_by_fix_sigma: false``, the fit before issue 14), with every sigma stated 3x
too large (a constant factor must not matter), and with each stated sigma off by a random factor
(log-normal, 0.3). Then the full path: ``stella.od.tables.run_od_files`` (what the CLI
calls) and the error of every output epoch against the truth.

Run: ``python benchmarks/bench_od.py`` (all variants, about a minute on 2 cores) or
``python benchmarks/bench_od.py --variants base thinned``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from stella.geometry.kepler import elements_to_state, propagate_two_body
from stella.io import atomic_write_table
from stella.io.spice import kernel_pool
from stella.od.api import ODConfig
from stella.od.fit import FitSettings
from stella.od.propagators import J2Propagator
from stella.od.tables import run_od_files

MU_DE421 = 4902.800066e9
START_UTC = "2025-02-20T00:00:00"
STEP_S = 1200.0
N_EPOCHS = 26_280
ELEMENTS = dict(a_m=1837.7e3, e=3.8e-4, i_rad=np.radians(90.0), raan_rad=np.radians(227.0),
                argp_rad=np.radians(295.0), nu_rad=np.radians(91.0))


@dataclasses.dataclass(frozen=True)
class Variant:
    name: str
    noise_m: float = 300.0
    outlier_fraction: float = 0.10
    n_fixes: int = 8000
    per_day: bool = False
    config: ODConfig = ODConfig()
    days: float = 365.0
    j2_truth: bool = False
    noise_mix_m: tuple[float, ...] = ()  # per-axis noise of each fix drawn from these (default: noise_m)
    sigma_factor: float = 1.0            # stated sigma_pos_m = factor x the true one
    sigma_jitter: float = 0.0            # ... times exp(N(0, jitter)): an imperfect covariance


VARIANTS = {
    "base": Variant("base: 300 m, 10 % outliers"),
    "base3d": Variant("300 m as 3-D RMS (173 m per axis), 10 %", noise_m=300.0 / np.sqrt(3.0)),
    "noise100": Variant("noise 100 m", noise_m=100.0),
    "noise1000": Variant("noise 1 km", noise_m=1000.0),
    "outliers30": Variant("30 % outliers", outlier_fraction=0.30),
    "thinned": Variant("one fix per day", per_day=True),
    "huber": Variant("base, loss huber", config=ODConfig(fit=FitSettings(loss="huber"))),
    "paper": Variant("base, paper objective (L-BFGS-B)", config=ODConfig(fit=FitSettings(loss="mean-distance"))),
    "window30": Variant("base, --window-days 30", config=ODConfig(window_days=30.0)),
    "mixed": Variant("mixed 100/300/1000 m, weighted by sigma_pos_m", noise_mix_m=(100.0, 300.0, 1000.0)),
    "mixed-unweighted": Variant("mixed 100/300/1000 m, unweighted", noise_mix_m=(100.0, 300.0, 1000.0),
                                config=ODConfig(weight_by_fix_sigma=False)),
    "mixed-sigma3x": Variant("mixed, weighted, every sigma stated 3x", noise_mix_m=(100.0, 300.0, 1000.0),
                             sigma_factor=3.0),
    "mixed-jitter": Variant("mixed, weighted, sigma off by log-normal 0.3", noise_mix_m=(100.0, 300.0, 1000.0),
                            sigma_jitter=0.3),
    "j2truth-2body": Variant("J2 truth 14 d, two-body, 1 arc", days=14.0, n_fixes=310, j2_truth=True),
    "j2truth-2body-w1": Variant("J2 truth 14 d, two-body, 1-day windows", days=14.0, n_fixes=310, j2_truth=True,
                                config=ODConfig(window_days=1.0)),
    "j2truth-j2": Variant("J2 truth 14 d, J2 propagator, 1 arc", days=14.0, n_fixes=310, j2_truth=True,
                          config=ODConfig(propagator="j2")),
}


def make_truth(pool, days: float, j2_truth: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Epochs (K,), inertial truth (K, 3) and Moon-fixed truth (K, 3)."""
    et0 = pool.utc_to_et(START_UTC)
    count = min(N_EPOCHS, int(round(days * 86400.0 / STEP_S)))
    et = et0 + STEP_S * np.arange(count)
    r0, v0 = elements_to_state(mu_m3_s2=MU_DE421, **ELEMENTS)
    if j2_truth:
        r_inertial, _ = J2Propagator(MU_DE421).propagate(np.concatenate([r0, v0]), et - et0)
    else:
        r_inertial, _ = propagate_two_body(r0, v0, et - et0, MU_DE421)
    R = pool.orbit_inertial_from_moon_fixed(et, et0)
    return et, r_inertial, np.einsum("kji,kj->ki", R, r_inertial)


def make_fixes(rng: np.random.Generator, et: np.ndarray, truth_moon: np.ndarray, variant: Variant):
    """Indices (N,) of the epochs with a fix, the fixes (N, 3), the outlier mask (N,) and the stated sigma_pos_m (N,)."""
    if variant.per_day:
        day = np.floor((et - et[0]) / 86400.0).astype(int)
        idx = np.array([rng.choice(np.flatnonzero(day == d)) for d in np.unique(day)])
    else:
        idx = np.sort(rng.choice(et.size, size=min(variant.n_fixes, et.size), replace=False))
    if variant.noise_mix_m:
        noise = rng.choice(np.asarray(variant.noise_mix_m, float), idx.size)
        fixes = truth_moon[idx] + rng.normal(0.0, 1.0, (idx.size, 3)) * noise[:, None]
    else:
        noise = np.full(idx.size, variant.noise_m)
        fixes = truth_moon[idx] + rng.normal(0.0, variant.noise_m, (idx.size, 3))
    outlier = rng.random(idx.size) < variant.outlier_fraction
    direction = rng.normal(size=(idx.size, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    fixes[outlier] += 10e3 * direction[outlier]
    stated = np.sqrt(3.0) * noise * variant.sigma_factor
    if variant.sigma_jitter:
        stated = stated * np.exp(rng.normal(0.0, variant.sigma_jitter, idx.size))
    return idx, fixes, outlier, stated


def write_inputs(folder: Path, et: np.ndarray, truth_moon: np.ndarray, idx: np.ndarray, fixes: np.ndarray,
                 sigma_pos_m: np.ndarray) -> None:
    K = et.size
    sigma = np.full(K, np.nan)
    sigma[idx] = sigma_pos_m
    image_id = np.arange(K, dtype=np.int64)
    status = np.array(["no-pose"] * K, dtype=object)
    status[idx] = "ok"
    xyz = np.full((K, 3), np.nan)
    xyz[idx] = fixes
    quat = np.tile([1.0, 0.0, 0.0, 0.0], (K, 1))
    atomic_write_table(folder / "estimates.parquet", {
        "image_id": image_id, "method": ["core-6"] * K, "status": list(status),
        "x_m": xyz[:, 0], "y_m": xyz[:, 1], "z_m": xyz[:, 2],
        "qw": quat[:, 0], "qx": quat[:, 1], "qy": quat[:, 2], "qz": quat[:, 3],
        "n_matches": np.full(K, 10, np.int64), "n_inliers": np.full(K, 8, np.int64), "runtime_s": np.full(K, 1.0),
        "sigma_pos_m": sigma})
    atomic_write_table(folder / "poses.parquet", {
        "image_id": image_id, "et_s": et, "x_m": truth_moon[:, 0], "y_m": truth_moon[:, 1], "z_m": truth_moon[:, 2]})


def stats(err: np.ndarray) -> dict[str, float]:
    return {"mean_m": float(np.mean(err)), "median_m": float(np.median(err)),
            "rms_m": float(np.sqrt(np.mean(err ** 2))), "max_m": float(np.max(err))}


def run_variant(key: str, variant: Variant, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    with kernel_pool() as pool:
        et, _, truth_moon = make_truth(pool, variant.days, variant.j2_truth)
    idx, fixes, outlier, stated_sigma = make_fixes(rng, et, truth_moon, variant)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        write_inputs(folder, et, truth_moon, idx, fixes, stated_sigma)
        started = time.perf_counter()
        od, table_path, _ = run_od_files(folder / "estimates.parquet", folder / "poses.parquet",
                                         folder / "od.parquet", method="core-6", config=variant.config)
        wall = time.perf_counter() - started
        table = pq.read_table(table_path).to_pydict()
    method = np.array(table["method"])
    xyz = np.stack([np.array(table[c]) for c in ("x_m", "y_m", "z_m")], axis=1)
    ids = np.array(table["image_id"])
    status = np.array(table["status"])
    is_od = method == "od"
    err_od = np.linalg.norm(xyz[is_od] - truth_moon[ids[is_od]], axis=1)
    sigma = np.array(table["sigma_pos_m"])[is_od]
    gated = (method == "core-od-gated") & (status == "ok")
    err_gated = np.linalg.norm(xyz[gated] - truth_moon[ids[gated]], axis=1)
    err_core = np.linalg.norm(fixes - truth_moon[idx], axis=1)
    flagged = od.fix_is_outlier
    return {
        "variant": key, "label": variant.name, "seed": seed, "epochs": int(et.size), "fixes": int(idx.size),
        "true_outliers": int(outlier.sum()), "flagged": int(flagged.sum()),
        "flag_recall": float((flagged & outlier).sum() / max(outlier.sum(), 1)),
        "false_flags": int((flagged & ~outlier).sum()),
        "od": stats(err_od), "sigma_rms_m": float(np.sqrt(np.mean(sigma ** 2))),
        "error_over_sigma": float(np.sqrt(np.mean(err_od ** 2)) / np.sqrt(np.mean(sigma ** 2))),
        "core": stats(err_core), "gated": stats(err_gated) if err_gated.size else None,
        "gate_kept": int(gated.sum()), "converged": bool(od.converged),
        "od_runtime_s": float(od.runtime_s), "wall_s": float(wall),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--seeds", type=int, nargs="+", default=[7])
    parser.add_argument("--json", type=Path, default=Path(__file__).parent / "results" / "od.json",
                        help="write the results here")
    args = parser.parse_args(argv)
    results = []
    print("| variant | seed | fixes | outliers flagged / true (false) | OD mean | median | RMS | max (m) "
          "| sigma RMS | core mean | gated mean (kept) | OD time (s) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for key, seed in ((k, s) for k in args.variants for s in args.seeds):
        r = run_variant(key, VARIANTS[key], seed)
        results.append(r)
        o, c, g = r["od"], r["core"], r["gated"]
        gated = f"{g['mean_m']:.1f} ({r['gate_kept']})" if g else "-"
        print(f"| {r['label']} | {seed} | {r['fixes']} | {r['flagged']} / {r['true_outliers']} ({r['false_flags']}) "
              f"| {o['mean_m']:.2f} | {o['median_m']:.2f} | {o['rms_m']:.2f} | {o['max_m']:.2f} "
              f"| {r['sigma_rms_m']:.2f} | {c['mean_m']:.1f} | {gated} | {r['od_runtime_s']:.2f} |"
              + ("" if r["converged"] else " NOT CONVERGED"), flush=True)
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
