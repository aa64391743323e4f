"""Property-based tests (hypothesis) of every boundary-table reader on random bad rows (issue 11).

Base tables are the valid files of the shared mini dataset (``test_contract.good``), plus small
matches and OD tables. Two properties, for every table of :data:`stella.io.schema.TABLES`:

* a row corrupted in a way its schema forbids (NaN or infinity where a number must be finite, a
  value past a bound, a missing value, a repeated key) is refused with one :class:`InputError`
  line that names the file and the column;
* a row overwritten with *arbitrary* values is either refused with one such line or, when
  accepted, really satisfies the schema (checked here independently of the validator), and the
  reader never raises anything else.
"""

from __future__ import annotations

import math

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_contract import good  # noqa: F401  (the shared valid folder, a module fixture)

from stella.errors import InputError
from stella.io.schema import CAMERA, TABLES, validate_record, validate_table

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@pytest.fixture(scope="module")
def base_tables(good):  # noqa: F811
    tables = {name: pq.read_table(good / f"{name}.parquet")
              for name in ("poses", "catalogue", "gt_ellipses", "detections", "priors", "estimates")}
    n = tables["estimates"].num_rows
    tables["matches"] = pa.table({"image_id": np.zeros(4, np.int64), "detection_index": np.arange(4, dtype=np.int64),
                                  "crater_id": np.arange(4, dtype=np.int64) + 100, "residual_px": np.full(4, 0.5)})
    tables["od"] = (tables["estimates"].append_column("sigma_pos_m", pa.array(np.full(n, 5.0)))
                    .append_column("et_s", pa.array(np.arange(n) * 60.0))
                    .append_column("fix_residual_m", pa.array(np.full(n, 3.0)))
                    .append_column("is_outlier", pa.array(np.zeros(n, bool)))
                    .append_column("gate_distance", pa.array(np.full(n, 0.5))))
    for name, table in tables.items():
        validate_table(table, TABLES[name], f"{name}.parquet")  # the bases are valid
    return tables


def _with_value(table: pa.Table, column: str, row: int, value) -> pa.Table:
    data = table.to_pydict()
    data[column][row] = value
    return pa.table(data, schema=table.schema)


def _assert_refused(table: pa.Table, name: str, column: str | None = None) -> str:
    source = f"/data/{name}.parquet"
    with pytest.raises(InputError) as info:
        validate_table(table, TABLES[name], source)
    message = str(info.value)
    assert "\n" not in message and message.startswith(source + ": "), message
    if column is not None:
        assert f"'{column}'" in message, message
    return message


def _numeric_columns(name):
    return [c for c in TABLES[name].columns if c.dtype in ("int64", "float64")]


def _forbidden_values(column) -> list:
    """Values the schema forbids for ``column`` (each must be refused)."""
    bad: list = []
    if column.dtype == "float64":
        bad += [math.inf, -math.inf] + ([] if column.nan else [math.nan])
    if column.low is not None:
        step = 1 if column.dtype == "int64" else max(abs(column.low) * 1e-6, 1e-6)
        bad.append(column.low if column.low_open else column.low - step)
    if column.high is not None:
        step = 1 if column.dtype == "int64" else max(abs(column.high) * 1e-6, 1e-6)
        bad.append(column.high if column.high_open else column.high + step)
    return [int(v) if column.dtype == "int64" else float(v) for v in bad]


@st.composite
def forbidden_cell(draw, tables):
    name = draw(st.sampled_from(sorted(TABLES)))
    columns = [c for c in _numeric_columns(name) if _forbidden_values(c) and c.name in tables[name].column_names]
    column = draw(st.sampled_from(columns))
    row = draw(st.integers(0, tables[name].num_rows - 1))
    value = draw(st.sampled_from(_forbidden_values(column)))
    return name, column.name, row, value


def test_forbidden_values_are_refused_naming_file_and_column(base_tables):
    @SETTINGS
    @given(forbidden_cell(base_tables))
    def check(cell):
        name, column, row, value = cell
        message = _assert_refused(_with_value(base_tables[name], column, row, value), name)
        # the first failing check may be a row check on another column (b_px > a_px after a_px
        # shrank), but then the row is the one corrupted
        assert f"'{column}', row {row}" in message or f"row {row}:" in message, message
    check()


@pytest.mark.parametrize("name", sorted(TABLES))
def test_missing_values_repeated_keys_and_wrong_types_are_refused(base_tables, name):
    table = base_tables[name]
    for column in TABLES[name].columns:
        if column.name not in table.column_names:
            continue
        _assert_refused(_with_value(table, column.name, 0, None), name, column.name)
        retyped = table.set_column(table.column_names.index(column.name), column.name,
                                   pa.array(["x"] * table.num_rows) if column.dtype != "string"
                                   else pa.array(np.zeros(table.num_rows)))
        _assert_refused(retyped, name, column.name)
    if TABLES[name].unique and table.num_rows > 1:
        data = table.to_pydict()
        for key in TABLES[name].unique:
            data[key][1] = data[key][0]
        _assert_refused(pa.table(data, schema=table.schema), name, TABLES[name].unique[0])


def _satisfies_schema(values: dict, name: str) -> bool:
    """Independent check of an accepted table: finiteness, bounds, a >= b, unit quaternions."""
    schema = TABLES[name]
    for column in schema.columns:
        if column.name not in values or column.dtype not in ("int64", "float64"):
            continue
        v = np.asarray(values[column.name], dtype=float)
        finite = np.isfinite(v)
        if column.dtype == "float64" and not (finite | (np.isnan(v) & column.nan)).all():
            return False
        v = v[finite]
        if column.low is not None and not np.all(v > column.low if column.low_open else v >= column.low):
            return False
        if column.high is not None and not np.all(v < column.high if column.high_open else v <= column.high):
            return False
    for a, b in (("a_px", "b_px"), ("a_m", "b_m")):
        if a in values and b in values and np.any(values[b] > values[a] * (1 + 1e-9)):
            return False
    if all(q in values for q in ("qw", "qx", "qy", "qz")):
        q = np.column_stack([values[k] for k in ("qw", "qx", "qy", "qz")])
        has = np.all(np.isfinite(q), axis=1)
        if np.any(np.abs(np.linalg.norm(q[has], axis=1) - 1.0) > 1e-6):
            return False
    return True


ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True, width=64)
ANY_INT = st.integers(-(2 ** 63), 2 ** 63 - 1)


@st.composite
def random_row(draw, tables):
    name = draw(st.sampled_from(sorted(TABLES)))
    row = draw(st.integers(0, tables[name].num_rows - 1))
    values = {}
    for column in _numeric_columns(name):
        if column.name in tables[name].column_names and draw(st.booleans()):
            values[column.name] = draw(ANY_INT if column.dtype == "int64" else ANY_FLOAT)
    return name, row, values


def test_random_rows_are_refused_in_one_line_or_really_valid(base_tables):
    @SETTINGS
    @given(random_row(base_tables))
    def check(case):
        name, row, values = case
        table = base_tables[name]
        for column, value in values.items():
            table = _with_value(table, column, row, value)
        source = f"/data/{name}.parquet"
        try:
            accepted = validate_table(table, TABLES[name], source)
        except InputError as exc:
            assert "\n" not in str(exc) and str(exc).startswith(source + ": ")
            return
        assert _satisfies_schema(accepted, name), (values, row)
    check()


@SETTINGS
@given(st.dictionaries(st.sampled_from([c.name for c in CAMERA.columns] + ["extra"]),
                       st.one_of(ANY_FLOAT, ANY_INT, st.text(max_size=4), st.none(), st.booleans()), max_size=8))
def test_camera_records_are_refused_in_one_line_or_valid(record):
    try:
        out = validate_record(record, CAMERA, "camera.json")
    except InputError as exc:
        assert "\n" not in str(exc) and str(exc).startswith("camera.json: ")
        return
    assert out["fx_px"] > 0 and out["fy_px"] > 0 and out["width_px"] >= 1 and out["height_px"] >= 1
    assert all(math.isfinite(out[k]) for k in ("fx_px", "fy_px", "cx_px", "cy_px"))
