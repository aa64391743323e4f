"""Files of ``stella od``: read and check the fixes and epochs, write ``od.parquet`` and its sidecar.

Inputs (docs/conventions.md): an estimates table (``image_id, method, status, x_m, y_m, z_m, qw..qz,
n_matches, n_inliers, runtime_s``), of which the rows of one method with ``status == "ok"`` are
the fixes (weighted by an optional ``sigma_pos_m`` column, see ``stella.od.api.fix_scales``); an
epochs table with ``image_id`` and ``et_s`` (any extra column is ignored: true
positions are never read). Output: the estimates columns plus ``sigma_pos_m, et_s,
fix_residual_m, is_outlier, gate_distance``, with method ``od`` for every epoch and
``core-od-gated`` for every row of the input method; a JSON sidecar (manifest + fitted orbits).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from stella.config import to_mapping
from stella.errors import InputError, describe_input
from stella.geometry.kepler import state_to_elements
from stella.io import atomic_write_json, atomic_write_table, build_manifest, read_table
from stella.io.readers import read_estimates
from stella.io.schema import ESTIMATES
from stella.od.api import ODConfig, OrbitDetermination, determine_orbit
from stella.od.frames import spice_frames

# The pose columns the OD copies (the optional per-pose sigmas are its inputs, and the optional identification
# time is STELLA-core's: neither is copied).
ESTIMATE_COLUMNS = tuple(n for n in ESTIMATES.names if n not in ("sigma_pos_m", "sigma_att_deg", "cid_runtime_s"))
OD_METHOD = "od"
GATED_METHOD = "core-od-gated"
GATED_REJECTED = "od-rejected"


@dataclasses.dataclass(frozen=True)
class ODInputs:
    """The checked inputs: the epochs (K,) and the rows of the chosen method (M,), fixes among them."""

    image_id: np.ndarray          # (K,) every epoch of the epochs file, in file order
    et_s: np.ndarray              # (K,) strictly increasing
    rows: dict[str, np.ndarray]   # estimates columns of the chosen method's rows (M,)
    row_epoch_index: np.ndarray   # (M,) index into the epochs of each row
    is_fix: np.ndarray            # (M,) status ok (and finite position)
    method: str

    @property
    def fix_positions_moon(self) -> np.ndarray:
        return np.stack([self.rows[c][self.is_fix] for c in ("x_m", "y_m", "z_m")], axis=1)

    @property
    def fix_et_s(self) -> np.ndarray:
        return self.et_s[self.row_epoch_index[self.is_fix]]

    @property
    def fix_sigma_m(self) -> np.ndarray | None:
        """(N,) ``sigma_pos_m`` of the fixes where the estimates carry that column, else None."""
        if "sigma_pos_m" not in self.rows:
            return None
        return self.rows["sigma_pos_m"][self.is_fix]


def _column(table: pa.Table, name: str, path: Path, kind: str) -> np.ndarray:
    column = table.column(name)
    try:
        if kind == "int":
            if column.null_count:
                bad = int(np.flatnonzero(np.asarray(column.is_null()))[0])
                raise InputError(describe_input(path, name, None, f"row {bad} is empty"))
            values = np.asarray(column.to_numpy(zero_copy_only=False))
            if not np.issubdtype(values.dtype, np.integer):
                raise InputError(describe_input(path, name, str(values.dtype), "must be an integer column"))
            return values.astype(np.int64)
        if kind == "float":
            return np.asarray(column.cast(pa.float64()).to_numpy(zero_copy_only=False), dtype=float)
        return np.asarray(column.cast(pa.string()).to_pylist(), dtype=object)
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError) as exc:
        raise InputError(describe_input(path, name, None, f"cannot be read as {kind} ({exc})")) from None


def read_od_inputs(estimates_path: str | Path, epochs_path: str | Path, method: str, min_fixes: int) -> ODInputs:
    """Read and check both files; every problem is one :class:`InputError` naming file, column, row, value.

    Parameters
    ----------
    estimates_path : str or pathlib.Path
        ``estimates.parquet`` of ``stella locate`` (camera centres m, ``MOON_FIXED``).
    epochs_path : str or pathlib.Path
        Any table with ``image_id`` and ``et_s`` (TDB s past J2000, strictly increasing).
    method : str
        Which estimates method supplies the fixes.
    min_fixes : int
        Fewest fixes (rows with status ``ok``) accepted.

    Returns
    -------
    inputs : ODInputs
        The K epochs and the M rows of ``method``, with the fixes among them marked.
    """
    estimates_path, epochs_path = Path(estimates_path), Path(epochs_path)
    epochs = read_table(epochs_path, required=("image_id", "et_s"))
    image_id = _column(epochs, "image_id", epochs_path, "int")
    et = _column(epochs, "et_s", epochs_path, "float")
    if image_id.size == 0:
        raise InputError(f"{epochs_path}: no rows")
    bad = np.flatnonzero(~np.isfinite(et))
    if bad.size:
        raise InputError(describe_input(epochs_path, "et_s", float(et[bad[0]]), f"row {bad[0]} is not a finite epoch"))
    back = np.flatnonzero(np.diff(et) <= 0)
    if back.size:
        k = int(back[0]) + 1
        raise InputError(describe_input(epochs_path, "et_s", float(et[k]),
                                        f"row {k} is not after row {k - 1} ({float(et[k - 1])!r}): epochs must increase"))
    order = np.argsort(image_id, kind="stable")
    dup = np.flatnonzero(np.diff(image_id[order]) == 0)
    if dup.size:
        k = int(order[dup[0] + 1])
        raise InputError(describe_input(epochs_path, "image_id", int(image_id[k]), f"row {k} repeats an image_id"))

    columns = read_estimates(estimates_path)
    for name in ESTIMATE_COLUMNS:  # the OD copies every estimates column into od.parquet
        if name not in columns:
            raise InputError(f"{estimates_path}: missing column '{name}'")
    methods = columns["method"]
    mine = np.flatnonzero(methods == method)
    if mine.size == 0:
        present = ", ".join(sorted({str(m) for m in methods})) or "none"
        raise InputError(describe_input(estimates_path, "method", method, f"no rows with this method (present: {present})"))
    rows: dict[str, np.ndarray] = {name: columns[name][mine] for name in ESTIMATE_COLUMNS}
    if "sigma_pos_m" in columns:  # per-fix uncertainty of stella locate (issue 14): weights
        rows["sigma_pos_m"] = np.asarray(columns["sigma_pos_m"], dtype=float)[mine]
    ids = rows["image_id"]
    pos = np.searchsorted(image_id[order], ids)
    pos = np.clip(pos, 0, image_id.size - 1)
    found = image_id[order][pos] == ids
    if not found.all():
        k = int(np.flatnonzero(~found)[0])
        raise InputError(describe_input(estimates_path, "image_id", int(ids[k]),
                                        f"row {int(mine[k])} has no epoch in {epochs_path}"))
    row_epoch = order[pos]
    seen = np.argsort(ids, kind="stable")
    dup = np.flatnonzero(np.diff(ids[seen]) == 0)
    if dup.size:
        k = int(seen[dup[0] + 1])
        raise InputError(describe_input(estimates_path, "image_id", int(ids[k]),
                                        f"row {int(mine[k])} repeats an image_id for method '{method}'"))
    is_fix = rows["status"] == "ok"
    for name in ("x_m", "y_m", "z_m"):
        bad = np.flatnonzero(is_fix & ~np.isfinite(rows[name]))
        if bad.size:
            k = int(bad[0])
            raise InputError(describe_input(estimates_path, name, float(rows[name][k]),
                                            f"row {int(mine[k])} (image_id {int(ids[k])}, status 'ok') is not finite"))
    if is_fix.sum() < min_fixes:
        raise InputError(describe_input(estimates_path, "status", None,
                                        f"method '{method}' has {int(is_fix.sum())} valid fixes (status 'ok'); "
                                        f"OD needs at least {min_fixes}"))
    return ODInputs(image_id, et, rows, row_epoch, is_fix, method)


def build_od_table(inputs: ODInputs, od: OrbitDetermination) -> pa.Table:
    """The ``od`` rows (one per epoch) and the ``core-od-gated`` rows (one per row of the method).

    Attitude of an ``od`` row: the core estimate's quaternion where the core returned a pose at
    that epoch (status ok), else NaN: the OD determines position only. ``n_matches`` /
    ``n_inliers`` of an ``od`` row: fixes used by its window / those not flagged as outliers;
    ``runtime_s``: the OD's run time shared equally among the epochs.

    Parameters
    ----------
    inputs : ODInputs
        The checked inputs (:func:`read_od_inputs`).
    od : OrbitDetermination
        The fit of the fixes of ``inputs``, predicted at every epoch of ``inputs``.

    Returns
    -------
    table : pyarrow.Table
        K + M rows: the estimates columns (positions m, ``MOON_FIXED``) plus ``sigma_pos_m`` (m),
        ``et_s``, ``fix_residual_m`` (m), ``is_outlier`` and ``gate_distance``.
    """
    K = inputs.image_id.size
    M = inputs.row_epoch_index.size
    quat = np.full((K, 4), np.nan)
    fix_rows = np.flatnonzero(inputs.is_fix)
    epoch_of_fix = inputs.row_epoch_index[fix_rows]
    for j, name in enumerate(("qw", "qx", "qy", "qz")):
        quat[epoch_of_fix, j] = inputs.rows[name][fix_rows]
    residual = np.full(K, np.nan)
    residual[epoch_of_fix] = od.fix_residual_m
    outlier = np.zeros(K, bool)
    outlier[epoch_of_fix] = od.fix_is_outlier
    gate = np.full(K, np.nan)
    gate[epoch_of_fix] = od.fix_gate_distance
    n_used = np.array([arc.residual_m.size for arc in od.arcs], dtype=np.int64)
    n_in = np.array([int((~arc.is_outlier).sum()) for arc in od.arcs], dtype=np.int64)
    window = np.clip(od.window_index, 0, None)
    ok = np.all(np.isfinite(od.position_moon), axis=1)

    # core-od-gated: the method's rows, with ok fixes kept only inside the gate.
    status = inputs.rows["status"].copy()
    keep = np.zeros(M, bool)
    keep[fix_rows] = od.fix_gate_keep
    status[inputs.is_fix & ~keep] = GATED_REJECTED
    row_sigma = np.full(M, np.nan)
    row_sigma[fix_rows] = np.sqrt(3.0) * od.fix_sigma_m
    row_residual = np.full(M, np.nan)
    row_residual[fix_rows] = od.fix_residual_m
    row_outlier = np.zeros(M, bool)
    row_outlier[fix_rows] = od.fix_is_outlier
    row_gate = np.full(M, np.nan)
    row_gate[fix_rows] = od.fix_gate_distance

    columns = {
        "image_id": np.concatenate([inputs.image_id, inputs.rows["image_id"]]),
        "method": [OD_METHOD] * K + [GATED_METHOD] * M,
        "status": [("ok" if good else "od-no-prediction") for good in ok] + [str(s) for s in status],
        "x_m": np.concatenate([od.position_moon[:, 0], inputs.rows["x_m"]]),
        "y_m": np.concatenate([od.position_moon[:, 1], inputs.rows["y_m"]]),
        "z_m": np.concatenate([od.position_moon[:, 2], inputs.rows["z_m"]]),
        "qw": np.concatenate([quat[:, 0], inputs.rows["qw"]]),
        "qx": np.concatenate([quat[:, 1], inputs.rows["qx"]]),
        "qy": np.concatenate([quat[:, 2], inputs.rows["qy"]]),
        "qz": np.concatenate([quat[:, 3], inputs.rows["qz"]]),
        "n_matches": np.concatenate([n_used[window], np.nan_to_num(inputs.rows["n_matches"], nan=-1).astype(np.int64)]),
        "n_inliers": np.concatenate([n_in[window], np.nan_to_num(inputs.rows["n_inliers"], nan=-1).astype(np.int64)]),
        "runtime_s": np.concatenate([np.full(K, od.runtime_s / K), inputs.rows["runtime_s"]]),
        "sigma_pos_m": np.concatenate([od.sigma_pos_m, row_sigma]),
        "et_s": np.concatenate([inputs.et_s, inputs.et_s[inputs.row_epoch_index]]),
        "fix_residual_m": np.concatenate([residual, row_residual]),
        "is_outlier": np.concatenate([outlier, row_outlier]),
        "gate_distance": np.concatenate([gate, row_gate]),
    }
    return pa.table({name: pa.array(values) for name, values in columns.items()})


def orbit_summary(inputs: ODInputs, od: OrbitDetermination, et_to_utc=None) -> dict[str, Any]:
    """Plain-data summary of the fitted orbits (per window) and the flagged fixes, for the sidecar.

    Parameters
    ----------
    inputs : ODInputs
        The checked inputs.
    od : OrbitDetermination
        The fit of their fixes.
    et_to_utc : callable or None
        ``et_s (K,) -> list of str`` (e.g. ``SpicePool.et_to_utc``) to add each window's reference
        epoch in UTC; None: no UTC.

    Returns
    -------
    summary : dict of str to Any
        Counts, outlier and gate-rejected image ids, and per window the state (``ORBIT_INERTIAL``,
        m and m/s), covariance, elements (m, degrees), sigmas (m) and fit stages.
    """
    fix_ids = inputs.rows["image_id"][inputs.is_fix]
    windows = []
    for w, (arc, initial, (start, end)) in enumerate(zip(od.arcs, od.initial, od.windows_et_s)):
        el = state_to_elements(arc.state[:3], arc.state[3:], od.mu_m3_s2)
        entry = {
            "window": w, "predicts_et_s": [start, end], "reference_et_s": arc.reference_s,
            "state_orbit_inertial_m_m_s": arc.state.tolist(),
            "covariance_m_m_s": arc.covariance.tolist(),
            "elements": {"a_m": float(el.a_m), "e": float(el.e), "i_deg": float(np.degrees(el.i_rad)),
                         "raan_deg": float(np.degrees(el.raan_rad)), "argp_deg": float(np.degrees(el.argp_rad)),
                         "arglat_deg": float(np.degrees(el.arglat_rad))},
            "sigma_fix_m": arc.sigma_fix_m, "n_fixes": int(arc.residual_m.size),
            "n_outliers": int(arc.is_outlier.sum()), "converged": arc.converged, "iterations": arc.iterations,
            "initial_orbit": {"method": initial.method, "median_residual_m": initial.median_residual_m,
                              "n_candidates": initial.n_candidates},
            "stages": [dataclasses.asdict(s) for s in arc.stages],
        }
        if et_to_utc is not None:
            entry["reference_utc"] = et_to_utc(np.array([arc.reference_s]))[0]
        windows.append(entry)
    return {
        "method_in": inputs.method, "propagator": od.propagator, "mu_m3_s2": od.mu_m3_s2,
        "converged": od.converged, "message": od.message, "runtime_s": od.runtime_s,
        "n_epochs": int(inputs.image_id.size), "n_fixes": int(inputs.is_fix.sum()),
        "n_outliers": int(od.fix_is_outlier.sum()), "n_gate_kept": int(od.fix_gate_keep.sum()),
        "outlier_image_ids": [int(i) for i in fix_ids[od.fix_is_outlier]],
        "gate_rejected_image_ids": [int(i) for i in fix_ids[~od.fix_gate_keep]],
        "windows": windows,
    }


def run_od_files(estimates_path: str | Path, epochs_path: str | Path, out_path: str | Path, method: str = "core-6",
                 config: ODConfig | None = None, meta_kernel: str | None = None, moon_frame: str = "IAU_MOON",
                 mu_m3_s2: float | None = None) -> tuple[OrbitDetermination, Path, Path]:
    """The whole ``stella od`` command as a library call: read, rotate, fit, write.

    ORBIT_INERTIAL is frozen at the first epoch of the epochs file (the mission start). ``mu_m3_s2``
    defaults to the GM of the SPICE kernel set. Writes ``out_path`` (Parquet) and
    ``out_path.with_suffix('.json')`` (manifest: resolved config, inputs with hashes, SPICE
    kernels, counts, and the orbit summary).

    Parameters
    ----------
    estimates_path : str or pathlib.Path
        ``estimates.parquet`` of ``stella locate`` (camera centres m, ``MOON_FIXED``).
    epochs_path : str or pathlib.Path
        Any table with ``image_id`` and ``et_s`` (TDB s past J2000), e.g. ``poses.parquet``.
    out_path : str or pathlib.Path
        The OD table to write (methods ``od`` and ``core-od-gated``, positions m in ``MOON_FIXED``).
    method : str
        Which estimates method supplies the fixes.
    config : ODConfig or None
        The OD settings (default :class:`stella.od.api.ODConfig`).
    meta_kernel : str or None
        SPICE meta-kernel replacing the embedded default.
    moon_frame : str
        The ``MOON_FIXED`` frame of the fixes (``IAU_MOON`` or ``MOON_ME``).
    mu_m3_s2 : float or None
        Lunar GM, m^3/s^2 (default: the kernel set's).

    Returns
    -------
    od : OrbitDetermination
        The fit (states in ``ORBIT_INERTIAL``, per-epoch sigmas m, outliers and gate).
    table_path : pathlib.Path
        The table written.
    sidecar_path : pathlib.Path
        The JSON sidecar written.
    """
    config = config or ODConfig()
    config.validate()
    out_path = Path(out_path)
    inputs = read_od_inputs(estimates_path, epochs_path, method, config.min_fixes)
    with spice_frames(float(inputs.et_s[0]), meta_kernel=meta_kernel, moon_frame=moon_frame) as frames:
        mu = float(mu_m3_s2) if mu_m3_s2 is not None else frames.moon_gm_m3_s2
        try:
            od = determine_orbit(inputs.fix_et_s, inputs.fix_positions_moon, inputs.et_s, mu, config,
                                 inertial_from_moon=frames.inertial_from_moon, fix_sigma_m=inputs.fix_sigma_m)
        except ValueError as exc:  # the fixes cannot be fitted: a property of the input data
            raise InputError(f"{estimates_path}: method '{method}': {exc}") from None
        summary = orbit_summary(inputs, od)
        spice_entry = frames.manifest
    table = build_od_table(inputs, od)
    atomic_write_table(out_path, table)
    sidecar = out_path.with_suffix(".json")
    manifest = build_manifest("stella od", config=to_mapping(config),
                              inputs={"estimates": estimates_path, "epochs": epochs_path},
                              counts={"epochs": int(inputs.image_id.size), "fixes": int(inputs.is_fix.sum()),
                                      "outliers": summary["n_outliers"], "gate_kept": summary["n_gate_kept"]},
                              spice=spice_entry, orbit_frame="ORBIT_INERTIAL", orbit=summary,
                              output=str(out_path))
    atomic_write_json(sidecar, manifest)
    return od, out_path, sidecar
