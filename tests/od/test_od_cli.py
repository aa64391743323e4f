"""``stella od`` end to end on a tiny two-day case, and its one-line errors."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from stella.cli import app
from stella.cli_support import run_app
from stella.geometry.kepler import elements_to_state, propagate_two_body
from stella.io import atomic_write_table
from stella.io.spice import kernel_pool

MU = 4902.800066e9


def _write_case(folder, noise_m=50.0, n_outliers=3, nan_row=None, swap_epochs=False, n_ok=None):
    with kernel_pool() as pool:
        et0 = pool.utc_to_et("2025-02-20T00:00:00")
        et = et0 + np.arange(0.0, 2 * 86400.0, 1200.0)
        R = pool.orbit_inertial_from_moon_fixed(et, et0)
    r0, v0 = elements_to_state(1837.7e3, 3.8e-4, np.radians(90), np.radians(227), np.radians(295), np.radians(91), MU)
    r_inertial, _ = propagate_two_body(r0, v0, et - et0, MU)
    truth = np.einsum("kji,kj->ki", R, r_inertial)
    K = et.size
    rng = np.random.default_rng(5)
    fix = rng.random(K) < 0.5
    if n_ok is not None:
        fix[:] = False
        fix[:n_ok] = True
    xyz = truth + rng.normal(0.0, noise_m, truth.shape)
    outliers = np.flatnonzero(fix)[:n_outliers * 7:7]
    xyz[outliers] += [8e3, -6e3, 0.0]
    xyz[~fix] = np.nan
    if nan_row is not None:
        xyz[nan_row, 1] = np.nan
        fix[nan_row] = True
    status = np.where(fix, "ok", "no-detections")
    ids = np.arange(K, dtype=np.int64) + 100
    atomic_write_table(folder / "estimates.parquet", {
        "image_id": ids, "method": ["core-6"] * K, "status": list(status),
        "x_m": xyz[:, 0], "y_m": xyz[:, 1], "z_m": xyz[:, 2],
        "qw": np.ones(K), "qx": np.zeros(K), "qy": np.zeros(K), "qz": np.zeros(K),
        "n_matches": np.full(K, 9, np.int64), "n_inliers": np.full(K, 7, np.int64), "runtime_s": np.full(K, 0.5)})
    et_file = et.copy()
    if swap_epochs:
        et_file[[10, 11]] = et_file[[11, 10]]
    atomic_write_table(folder / "poses.parquet", {"image_id": ids, "et_s": et_file, "x_m": truth[:, 0]})
    return truth, fix, ids[outliers]


def _run(argv):
    with pytest.raises(SystemExit) as exc:
        run_app(app, argv)
    return exc.value.code


def test_od_command_writes_od_and_gated_rows(tmp_path, capsys):
    truth, fix, outlier_ids = _write_case(tmp_path)
    out = tmp_path / "od.parquet"
    code = _run(["od", "--estimates", str(tmp_path / "estimates.parquet"), "--epochs", str(tmp_path / "poses.parquet"),
                 "--method", "core-6", "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    table = pq.read_table(out).to_pydict()
    method = np.array(table["method"])
    od = method == "od"
    assert od.sum() == truth.shape[0] and (method == "core-od-gated").sum() == truth.shape[0]
    assert set(np.array(table["status"])[od]) == {"ok"}
    xyz = np.stack([np.array(table[c]) for c in ("x_m", "y_m", "z_m")], axis=1)
    error = np.linalg.norm(xyz[od] - truth, axis=1)
    assert np.max(error) < 30.0                      # 50 m fixes, ~70 of them
    sigma = np.array(table["sigma_pos_m"])[od]
    assert np.all(sigma > 0) and np.sqrt(np.mean(error ** 2)) < 3 * np.sqrt(np.mean(sigma ** 2))
    # attitude: the core's where it had a pose, NaN elsewhere
    qw = np.array(table["qw"])[od]
    assert np.all(qw[fix] == 1.0) and np.all(np.isnan(qw[~fix]))
    gated_status = np.array(table["status"])[method == "core-od-gated"]
    gated_ids = np.array(table["image_id"])[method == "core-od-gated"]
    assert set(gated_ids[gated_status == "od-rejected"]) == set(outlier_ids)
    sidecar = json.loads((tmp_path / "od.json").read_text())
    assert sorted(sidecar["orbit"]["outlier_image_ids"]) == sorted(int(i) for i in outlier_ids)
    assert abs(sidecar["orbit"]["windows"][0]["elements"]["a_m"] - 1837.7e3) < 100.0
    assert sidecar["spice"]["moon_frame"] == "IAU_MOON"


@pytest.mark.parametrize("case, expected", [
    (dict(nan_row=4), "column 'y_m', row 4: value nan"),
    (dict(swap_epochs=True), "row 11 is not after row 10"),
    (dict(n_ok=4, n_outliers=0), "4 valid fixes"),
])
def test_od_command_reports_bad_input_in_one_line(tmp_path, capsys, case, expected):
    _write_case(tmp_path, **case)
    code = _run(["od", "--estimates", str(tmp_path / "estimates.parquet"), "--epochs", str(tmp_path / "poses.parquet"),
                 "--out", str(tmp_path / "od.parquet")])
    err = capsys.readouterr().err
    assert code == 2
    assert expected in err and err.count("\n") == 1 and "Traceback" not in err


def test_od_command_rejects_unknown_method(tmp_path, capsys):
    _write_case(tmp_path)
    code = _run(["od", "--estimates", str(tmp_path / "estimates.parquet"), "--epochs", str(tmp_path / "poses.parquet"),
                 "--method", "core-9", "--out", str(tmp_path / "od.parquet")])
    assert code == 2 and "present: core-6" in capsys.readouterr().err


def test_od_command_flags_reach_the_config(tmp_path, capsys):
    truth, _, _ = _write_case(tmp_path, n_outliers=0)
    out = tmp_path / "od.parquet"
    code = _run(["od", "--estimates", str(tmp_path / "estimates.parquet"), "--epochs", str(tmp_path / "poses.parquet"),
                 "--out", str(out), "--window-days", "1", "--loss", "huber", "--set", "gate_k=3.5"])
    assert code == 0, capsys.readouterr().err
    sidecar = json.loads((tmp_path / "od.json").read_text())
    assert sidecar["config"]["window_days"] == 1.0 and sidecar["config"]["fit"]["loss"] == "huber"
    assert sidecar["config"]["gate_k"] == 3.5 and len(sidecar["orbit"]["windows"]) == 2
    table = pq.read_table(out).to_pydict()
    od = np.array(table["method"]) == "od"
    xyz = np.stack([np.array(table[c]) for c in ("x_m", "y_m", "z_m")], axis=1)[od]
    assert np.max(np.linalg.norm(xyz - truth, axis=1)) < 60.0
    assert _run(["od", "--estimates", str(tmp_path / "estimates.parquet"), "--epochs", str(tmp_path / "poses.parquet"),
                 "--out", str(out), "--loss", "l1"]) == 2
    assert "fit.loss" in capsys.readouterr().err
