"""Every boundary table through every command that reads it: a bad value gives one line naming the
file, the column (or field), the row and the value; exit code 2, no traceback (stella.io.schema)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from test_locate import make_mini_dataset

from stella.cli_support import run_app
from stella.errors import InputError
from stella.io import atomic_write_table
from stella.io.readers import read_matches

STELLA_COMMANDS = {
    "simulate-detections": lambda d: ["simulate-detections", "--dataset", str(d), "--out", str(d / "out_det.parquet")],
    "make-priors": lambda d: ["make-priors", "--dataset", str(d), "--out", str(d / "out_pri.parquet")],
    "metrics": lambda d: ["metrics", "--estimates", str(d / "estimates.parquet"), "--poses", str(d),
                          "--out", str(d / "metrics.json")],
    "od": lambda d: ["od", "--estimates", str(d / "estimates.parquet"), "--epochs", str(d / "poses.parquet"),
                     "--method", "core", "--out", str(d / "od.parquet")],
    "locate": lambda d: ["locate", "--detections", str(d / "detections.parquet"), "--priors", str(d / "priors.parquet"),
                         "--catalogue", str(d / "catalogue.parquet"), "--camera", str(d / "camera.json"),
                         "--out", str(d / "out_est.parquet")],
}
DATAGEN_COMMANDS = {
    "masks": lambda d: ["masks", "--dataset", str(d), "--catalogue", str(d / "catalogue.parquet")],
    "render": lambda d: ["render", "--poses", str(d / "poses.parquet"), "--catalogue", str(d / "catalogue.parquet"),
                         "--out", str(d / "render")],
}
#: Which commands read each file.
READERS = {
    "poses.parquet": ["simulate-detections", "make-priors", "metrics", "masks", "render"],
    "camera.json": ["simulate-detections", "locate", "masks", "render"],
    "catalogue.parquet": ["locate", "masks", "render"],
    "gt_ellipses.parquet": ["simulate-detections"],
    "detections.parquet": ["locate"],
    "priors.parquet": ["locate"],
    "estimates.parquet": ["metrics", "od"],
}

# (file, kind, column, row, bad value, text the message must show)
TABLE_CASES = [
    ("poses.parquet", "missing", "qw", None, None, "missing column 'qw'"),
    ("poses.parquet", "dtype", "image_id", None, None, "column 'image_id' has type string, expected int64"),
    ("poses.parquet", "value", "y_m", 1, np.nan, "value nan is not a finite number"),
    ("poses.parquet", "value", "image_id", 1, 0, "value 0 appears more than once"),
    ("poses.parquet", "value", "qw", 0, 0.05, "value 0.05 gives a quaternion (qw, qx, qy, qz) of norm"),
    ("gt_ellipses.parquet", "missing", "b_px", None, None, "missing column 'b_px'"),
    ("gt_ellipses.parquet", "dtype", "x_px", None, None, "column 'x_px' has type string, expected float64"),
    ("gt_ellipses.parquet", "value", "x_px", 2, np.nan, "value nan is not a finite number"),
    ("gt_ellipses.parquet", "value", "a_px", 3, 0.0, "value 0.0 must be positive"),
    ("gt_ellipses.parquet", "value", "b_px", 3, -1.0, "value -1.0 must be positive"),
    ("gt_ellipses.parquet", "value", "b_px", 3, 1e6, "value 1000000.0 exceeds a_px"),
    ("gt_ellipses.parquet", "value", "theta_rad", 4, 3.2, "value 3.2 is outside [0, pi)"),
    ("gt_ellipses.parquet", "value", "theta_rad", 4, -0.1, "value -0.1 is outside [0, pi)"),
    ("gt_ellipses.parquet", "copy_row", "image_id", 1, 0, "value 0 appears more than once with crater_id"),
    ("gt_ellipses.parquet", "value", "image_id", 5, 999, "value 999 has no pose in"),
    ("detections.parquet", "missing", "theta_rad", None, None, "missing column 'theta_rad'"),
    ("detections.parquet", "dtype", "image_id", None, None, "column 'image_id' has type string, expected int64"),
    ("detections.parquet", "value", "y_px", 2, np.nan, "value nan is not a finite number"),
    ("detections.parquet", "value", "a_px", 1, -3.0, "value -3.0 must be positive"),
    ("detections.parquet", "value", "b_px", 1, 1e6, "value 1000000.0 exceeds a_px"),
    ("detections.parquet", "value", "theta_rad", 0, 3.5, "value 3.5 is outside [0, pi)"),
    ("detections.parquet", "value", "image_id", 3, 999, "value 999 has no prior in"),
    ("priors.parquet", "missing", "sigma_pos_m", None, None, "missing column 'sigma_pos_m'"),
    ("priors.parquet", "dtype", "x_m", None, None, "column 'x_m' has type string, expected float64"),
    ("priors.parquet", "value", "z_m", 1, np.nan, "value nan is not a finite number"),
    ("priors.parquet", "value", "sigma_att_deg", 1, -1.0, "value -1.0 must be >= 0"),
    ("priors.parquet", "value", "image_id", 1, 0, "value 0 appears more than once"),
    ("catalogue.parquet", "missing", "rim_height_m", None, None, "missing column 'rim_height_m'"),
    ("catalogue.parquet", "dtype", "crater_id", None, None, "column 'crater_id' has type string, expected int64"),
    ("catalogue.parquet", "value", "a_m", 7, np.nan, "value nan is not a finite number"),
    ("catalogue.parquet", "value", "b_m", 7, 0.0, "value 0.0 must be positive"),
    ("catalogue.parquet", "value", "b_m", 7, 1e9, "value 1000000000.0 exceeds a_m"),
    ("catalogue.parquet", "value", "theta_rad", 7, 3.2, "value 3.2 is outside [0, pi)"),
    ("catalogue.parquet", "value", "crater_id", 7, 100, "value 100 appears more than once"),
    ("estimates.parquet", "missing", "status", None, None, "missing column 'status'"),
    ("estimates.parquet", "dtype", "n_inliers", None, None, "column 'n_inliers' has type string, expected int64"),
    ("estimates.parquet", "value", "x_m", 1, np.nan, "value nan is not finite although status is 'ok'"),
    ("estimates.parquet", "value", "image_id", 1, 0, "appears more than once with method 'core'"),
]
CAMERA_CASES = [
    ("missing", "fy_px", None, "missing field 'fy_px'"),
    ("value", "fx_px", "wide", "field 'fx_px', value 'wide': is not a finite number"),
    ("value", "cx_px", float("nan"), "field 'cx_px', value nan: is not a finite number"),
    ("value", "fy_px", -5.0, "field 'fy_px', value -5.0: must be positive"),
    ("value", "width_px", 10.5, "field 'width_px', value 10.5: expected an integer"),
]


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    """A valid folder: dataset files, detections, priors and estimates."""
    folder = tmp_path_factory.mktemp("contract")
    scenes, _ = make_mini_dataset(folder, n_images=3)
    poses = pq.read_table(folder / "poses.parquet")
    sun = np.tile([0.0, 0.0, 1.0], (poses.num_rows, 1))
    for k, name in enumerate(("sun_x", "sun_y", "sun_z")):
        poses = poses.append_column(name, pa.array(sun[:, k]))
    poses = poses.append_column("et_s", pa.array(np.arange(poses.num_rows) * 60.0))
    pq.write_table(poses, folder / "poses.parquet")
    for argv in (STELLA_COMMANDS["simulate-detections"](folder), STELLA_COMMANDS["make-priors"](folder)):
        with pytest.raises(SystemExit) as exit_info:
            _run_stella(argv)
        assert exit_info.value.code in (0, None)
    (folder / "out_det.parquet").rename(folder / "detections.parquet")
    (folder / "out_pri.parquet").rename(folder / "priors.parquet")
    n = poses.num_rows
    atomic_write_table(folder / "estimates.parquet", {
        "image_id": np.arange(n, dtype=np.int64), "method": pa.array(["core"] * n), "status": pa.array(["ok"] * n),
        **{k: poses[k].to_numpy() for k in ("x_m", "y_m", "z_m", "qw", "qx", "qy", "qz")},
        "n_matches": np.full(n, 10, dtype=np.int64), "n_inliers": np.full(n, 9, dtype=np.int64),
        "runtime_s": np.full(n, 0.1)})
    return folder


def _run_stella(argv):
    from stella.cli import app

    run_app(app, argv)


def _run(command: str, folder) -> None:
    if command in STELLA_COMMANDS:
        from stella.cli import app

        argv = STELLA_COMMANDS[command](folder)
    else:
        from datagen.cli import app

        argv = DATAGEN_COMMANDS[command](folder)
    run_app(app, argv)


def _corrupt(path, kind: str, column: str, row, value) -> None:
    table = pq.read_table(path)
    if kind == "missing":
        table = table.drop_columns([column])
    elif kind == "dtype":
        table = table.set_column(table.column_names.index(column), column, table[column].cast(pa.string()))
    elif kind == "copy_row":  # the same (image_id, crater_id) twice
        data = table.to_pydict()
        for name in data:
            data[name][row] = data[name][value]
        table = pa.table(data, schema=table.schema)
    else:
        data = table.to_pydict()
        data[column][row] = value
        table = pa.table(data, schema=table.schema)
    pq.write_table(table, path)


def _assert_one_line(capsys, code, path, *texts) -> None:
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.count("\n") == 1 and err.startswith("error: ") and "Traceback" not in err, err
    assert str(path) in err, err
    for text in texts:
        assert text in err, err


@pytest.mark.parametrize("file, kind, column, row, value, text, command",
                         [(*case, command) for case in TABLE_CASES for command in READERS[case[0]]],
                         ids=lambda v: str(v) if not isinstance(v, float) else repr(v))
def test_a_bad_table_value_is_one_line_naming_file_column_row_and_value(good, tmp_path, capsys, file, kind, column,
                                                                       row, value, text, command):
    folder = tmp_path / "d"
    shutil.copytree(good, folder)
    _corrupt(folder / file, kind, column, row, value)
    with pytest.raises(SystemExit) as exit_info:
        _run(command, folder)
    where = [f"column '{column}', row {row}:"] if kind in ("value", "copy_row") else []
    _assert_one_line(capsys, exit_info.value.code, folder / file, text, *where)


@pytest.mark.parametrize("kind, field, value, text, command",
                         [(*case, command) for case in CAMERA_CASES for command in READERS["camera.json"]])
def test_a_bad_camera_field_is_one_line_naming_file_field_and_value(good, tmp_path, capsys, kind, field, value, text,
                                                                   command):
    folder = tmp_path / "d"
    shutil.copytree(good, folder)
    camera = json.loads((folder / "camera.json").read_text())
    if kind == "missing":
        del camera[field]
    else:
        camera[field] = value
    (folder / "camera.json").write_text(json.dumps(camera))
    with pytest.raises(SystemExit) as exit_info:
        _run(command, folder)
    _assert_one_line(capsys, exit_info.value.code, folder / "camera.json", text)


def test_matches_table_is_checked_by_the_same_validator(tmp_path):
    path = tmp_path / "estimates.matches.parquet"
    atomic_write_table(path, {"image_id": np.array([0, 0, 1]), "detection_index": np.array([0, 1, 0]),
                              "crater_id": np.array([5, 6, 5]), "residual_px": np.array([0.5, np.nan, 0.2])})
    assert read_matches(path)["crater_id"].tolist() == [5, 6, 5]  # NaN residual: allowed ("no residual")
    atomic_write_table(path, {"image_id": np.array([0, 0, 1]), "detection_index": np.array([0, 0, 0]),
                              "crater_id": np.array([5, 6, 5]), "residual_px": np.array([0.5, 0.1, 0.2])})
    with pytest.raises(InputError, match=r"column 'image_id', row 1: value 0 appears more than once with "
                                         r"detection_index 0 \(row 0\)"):
        read_matches(path)
