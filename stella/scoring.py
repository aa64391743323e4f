"""Pose metrics of estimates against the true poses: ``metrics.json`` (docs/conventions.md).

Per method: image counts by status, and mean / median / std / RMS / p95 of the paper's three
metrics (section 5.2) -- position error, angular error, observed surface error -- and of the
runtime. Rows without an attitude (``od`` rows where the core had none) count for the position
error only.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stella.datasets import poses_file, read_poses
from stella.geometry import angular_error_rad, position_error_m, quaternion_to_matrix, surface_error_m
from stella.io import atomic_write_json, build_manifest
from stella.io.readers import read_estimates


def _stats(values: np.ndarray) -> dict:
    values = values[np.isfinite(values)]
    if values.size == 0:
        return {"count": 0, "mean": None, "median": None, "std": None, "rms": None, "p95": None, "max": None}
    return {"count": int(values.size), "mean": float(values.mean()), "median": float(np.median(values)),
            "std": float(values.std()), "rms": float(np.sqrt(np.mean(values ** 2))),
            "p95": float(np.percentile(values, 95)), "max": float(values.max())}


def image_errors(data: dict[str, np.ndarray], true_ids: np.ndarray, true_pos: np.ndarray,
                 true_R: np.ndarray) -> dict[str, dict[str, np.ndarray]]:
    """Per method, per image: the three errors against the true poses (NaN where there is no pose).

    Parameters
    ----------
    data : dict of str to numpy.ndarray
        Estimates columns (:func:`stella.io.readers.read_estimates`); camera centres m, ``MOON_FIXED``.
    true_ids : numpy.ndarray of int64, shape (N,)
        Image ids of the true poses.
    true_pos : numpy.ndarray of shape (N, 3)
        True camera centres, m, ``MOON_FIXED``.
    true_R : numpy.ndarray of shape (N, 3, 3)
        True ``R_moon_from_cam``.

    Returns
    -------
    errors : dict of str to dict of str to numpy.ndarray
        Method -> ``image_id``, ``status``, ``ok`` (a pose), ``rows`` (indices into ``data``),
        ``position_error_m``, ``angular_error_deg``, ``surface_error_m`` (the last two also NaN
        without an attitude).
    """
    lookup = {int(i): k for k, i in enumerate(true_ids)}
    method = data["method"].astype(str)
    status = data["status"].astype(str)
    position = np.column_stack([data[k] for k in ("x_m", "y_m", "z_m")]).reshape(-1, 3)
    quat = np.column_stack([data[k] for k in ("qw", "qx", "qy", "qz")]).reshape(-1, 4)
    out: dict = {}
    for name in sorted(set(method.tolist())):
        sel = np.flatnonzero(method == name)
        rows = np.array([lookup[int(i)] for i in data["image_id"][sel]], dtype=np.int64)
        pos = position[sel]
        ok = (status[sel] == "ok") & np.all(np.isfinite(pos), axis=1)
        att = ok & np.all(np.isfinite(quat[sel]), axis=1)
        p_err, ang, surf = (np.full(sel.size, np.nan) for _ in range(3))
        if ok.any():
            p_err[ok] = position_error_m(pos[ok], true_pos[rows[ok]])
        if att.any():
            R_est = quaternion_to_matrix(quat[sel][att])
            ang[att] = np.degrees(angular_error_rad(R_est, true_R[rows[att]]))
            surf[att] = surface_error_m(pos[att], R_est, true_pos[rows[att]], true_R[rows[att]])
        out[name] = {"image_id": data["image_id"][sel], "status": status[sel], "ok": ok, "rows": sel,
                     "position_error_m": p_err, "angular_error_deg": ang, "surface_error_m": surf}
    return out


def score_estimates(estimates_path: str | Path, poses_path: str | Path) -> dict:
    """Metrics per method of an estimates table against the true poses of a dataset.

    Parameters
    ----------
    estimates_path : str or pathlib.Path
        Estimates table (camera centres m and attitudes in ``MOON_FIXED``).
    poses_path : str or pathlib.Path
        ``poses.parquet`` (or the dataset folder) with the true poses.

    Returns
    -------
    metrics : dict of str to dict
        Per method: image counts by status and statistics (count, mean, median, std, rms, p95,
        max) of ``position_error_m``, ``angular_error_deg``, ``surface_error_m`` and ``runtime_s``.
    """
    true_ids, true_pos, true_R = read_poses(poses_path)
    data = read_estimates(estimates_path, known_image_ids=true_ids, poses_source=poses_file(poses_path))
    runtime = data["runtime_s"] if "runtime_s" in data else np.full(data["method"].size, np.nan)
    cid_runtime = data["cid_runtime_s"] if "cid_runtime_s" in data else np.full(data["method"].size, np.nan)
    out: dict = {}
    for name, e in image_errors(data, true_ids, true_pos, true_R).items():
        n_images, n_posed = int(e["ok"].size), int(e["ok"].sum())
        statuses, counts = np.unique(e["status"], return_counts=True)
        out[name] = {
            "images": n_images, "with_pose": n_posed,
            "fraction_with_pose": float(n_posed / n_images) if n_images else 0.0,
            "statuses": {str(s): int(c) for s, c in zip(statuses, counts)},
            "position_error_m": _stats(e["position_error_m"]), "angular_error_deg": _stats(e["angular_error_deg"]),
            "surface_error_m": _stats(e["surface_error_m"]), "runtime_s": _stats(runtime[e["rows"]]),
            "cid_runtime_s": _stats(cid_runtime[e["rows"]]),
        }
    return out


def format_metrics(metrics: dict) -> str:
    """A text table of :func:`score_estimates`' result.

    Parameters
    ----------
    metrics : dict of str to dict
        Per-method metrics as returned by :func:`score_estimates`.

    Returns
    -------
    text : str
        One header line and one line per method (errors in m and degrees, runtime in s).
    """
    lines = [f"{'method':<16} {'images':>7} {'pose %':>7} {'pos mean m':>11} {'pos med m':>10} {'pos rms m':>10} "
             f"{'ang med deg':>12} {'surf med m':>11} {'rt med s':>9}"]

    def fmt(v, spec):
        return format(v, spec) if v is not None else "-"

    for name, m in metrics.items():
        p, a, s, r = m["position_error_m"], m["angular_error_deg"], m["surface_error_m"], m["runtime_s"]
        lines.append(f"{name:<16} {m['images']:>7d} {100 * m['fraction_with_pose']:>7.1f} {fmt(p['mean'], '11.1f')} "
                     f"{fmt(p['median'], '10.1f')} {fmt(p['rms'], '10.1f')} {fmt(a['median'], '12.5f')} "
                     f"{fmt(s['median'], '11.1f')} {fmt(r['median'], '9.3f')}")
    return "\n".join(lines)


def write_metrics(estimates_paths: list[str | Path], poses_path: str | Path, out_path: str | Path) -> dict:
    """Score one or more estimates files (e.g. ``estimates.parquet`` and ``od.parquet``); write ``metrics.json``.

    Parameters
    ----------
    estimates_paths : list of str or pathlib.Path
        Estimates tables (camera centres m and attitudes in ``MOON_FIXED``).
    poses_path : str or pathlib.Path
        ``poses.parquet`` (or the dataset folder) with the true poses.
    out_path : str or pathlib.Path
        The ``metrics.json`` to write (with its manifest inside).

    Returns
    -------
    metrics : dict of str to dict
        Per method: counts per status and mean/median/std/rms of ``position_error_m``,
        ``angular_error_deg``, ``surface_error_m`` and ``runtime_s``.
    """
    metrics: dict = {}
    for path in estimates_paths:
        for name, m in score_estimates(path, poses_path).items():
            metrics[name] = m
    manifest = build_manifest("stella metrics", inputs={"poses": poses_file(poses_path),
                                                        **{f"estimates_{k}": p for k, p in enumerate(estimates_paths)}})
    atomic_write_json(out_path, {"methods": metrics, "manifest": manifest})
    return metrics


__all__ = ["image_errors", "score_estimates", "format_metrics", "write_metrics"]
