"""The boundary tables of docs/conventions.md, named once, and the one validator every reader uses.

Each table is a :class:`TableSchema`: its columns (name, dtype, unit, whether NaN is allowed,
value range), the columns that are jointly unique, and row checks that involve several columns
(``b_px <= a_px``, unit quaternions). :func:`validate_table` checks a pyarrow table against a
schema and returns the validated columns as numpy arrays; the first problem raises
:class:`stella.errors.InputError` with one line naming the file, the column, the row and the
value, e.g. ``X/gt_ellipses.parquet: column 'b_px', row 3: value 5.0 exceeds a_px 4.0``. So a bad
file gets the same message whichever command reads it.

``camera.json`` is a JSON object, checked by :func:`validate_record` against :data:`CAMERA`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from stella.errors import InputError
from stella.geometry.constants import MOON_RADIUS_M

UNIT_TOLERANCE = 1e-6  # |q| - 1 allowed for quaternions


@dataclasses.dataclass(frozen=True)
class Column:
    """One column of a boundary table.

    ``dtype`` is ``int64``, ``float64``, ``string`` or ``bool``. A float column must be finite
    unless ``nan`` (then NaN, never infinity, is allowed: "no value"). ``low`` / ``high`` bound
    the values (``low_open`` / ``high_open`` make the bound strict); ``range_text`` is how the
    range reads in an error (e.g. ``[0, pi)``).
    """

    name: str
    dtype: str
    required: bool = True
    nan: bool = False
    low: float | None = None
    low_open: bool = False
    high: float | None = None
    high_open: bool = False
    range_text: str | None = None
    meaning: str = ""
    high_text: str | None = None  # the problem when only the (sanity) upper bound fails

    def describe_range(self) -> str:
        """How the column's range reads in an error (``is outside [0, pi)``, ``must be positive``...).

        Returns
        -------
        text : str
            The problem, to follow ``value V``.
        """
        if self.range_text:
            return self.range_text if self.range_text.startswith("is ") else f"is outside {self.range_text}"
        if self.low == 0 and self.low_open and self.high is None:
            return "must be positive"
        if self.high is None:
            return f"must be {'>' if self.low_open else '>='} {self.low:g}"
        if self.low is None:
            return f"must be {'<' if self.high_open else '<='} {self.high:g}"
        left, right = "(" if self.low_open else "[", ")" if self.high_open else "]"
        return f"is outside {left}{self.low:g}, {self.high:g}{right}"


@dataclasses.dataclass(frozen=True)
class RowCheck:
    """A check over several columns: ``bad(columns)`` is the mask of failing rows; the error
    names ``column`` and reads ``value {value} {problem(columns, row)}``."""

    column: str
    bad: Callable[[Mapping[str, np.ndarray]], np.ndarray]
    problem: Callable[[Mapping[str, np.ndarray], int], str]
    needs: tuple[str, ...] = ()  # run only when these (optional) columns are present


@dataclasses.dataclass(frozen=True)
class TableSchema:
    """A boundary table: file name, columns, jointly unique key columns, row checks."""

    name: str
    file: str
    columns: tuple[Column, ...]
    unique: tuple[str, ...] = ()
    checks: tuple[RowCheck, ...] = ()

    @property
    def required(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.columns if c.required)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.columns)

    def column(self, name: str) -> Column:
        """The column named ``name``.

        Parameters
        ----------
        name : str
            The column's name.

        Returns
        -------
        column : Column
            Its description.

        Raises
        ------
        KeyError
            When the schema has no such column.
        """
        for column in self.columns:
            if column.name == name:
                return column
        raise KeyError(name)


# ----------------------------------------------------------------------------- row checks
def _b_exceeds_a(a: str, b: str) -> RowCheck:
    return RowCheck(b, lambda c: c[b] > c[a] * (1 + 1e-9), lambda c, k: f"exceeds {a} {float(c[a][k])!r}")


def _unit_quaternion(prefix: str = "q") -> RowCheck:
    names = tuple(f"{prefix}{s}" for s in "wxyz")

    def norm(c):
        return np.sqrt(sum(c[n] ** 2 for n in names))

    return RowCheck(names[0], lambda c: np.abs(norm(c) - 1.0) > UNIT_TOLERANCE,
                    lambda c, k: f"gives a quaternion ({', '.join(names)}) of norm {float(norm(c)[k]):.9f}, "
                                 "expected 1")


def _unit_sun() -> RowCheck:
    names = ("sun_x", "sun_y", "sun_z")

    def norm(c):
        return np.sqrt(sum(c[n] ** 2 for n in names))

    # NaN marks an unknown Sun (poses for ground truth only).
    return RowCheck("sun_x", lambda c: (np.abs(norm(c) - 1.0) > 1e-3) & ~np.isnan(norm(c)),
                    lambda c, k: f"gives a Sun direction (sun_x, sun_y, sun_z) of norm {float(norm(c)[k]):.6f}, "
                                 "expected 1", needs=names)


def _above_moon() -> RowCheck:
    def radius(c):
        return np.sqrt(c["x_m"] ** 2 + c["y_m"] ** 2 + c["z_m"] ** 2)

    return RowCheck("x_m", lambda c: radius(c) <= MOON_RADIUS_M,
                    lambda c, k: f"puts the camera at radius {float(radius(c)[k]):.1f} m, not above the Moon's "
                                 f"{MOON_RADIUS_M:.0f} m sphere (positions are MOON_FIXED metres)")


def _finite_unit_quaternion() -> RowCheck:
    """Rows with an attitude (all four components finite) must hold a unit quaternion; NaN means none."""
    names = ("qw", "qx", "qy", "qz")

    def norm(c):
        return np.sqrt(sum(c[n] ** 2 for n in names))

    return RowCheck("qw", lambda c: np.all([np.isfinite(c[n]) for n in names], axis=0) & (np.abs(norm(c) - 1.0) > UNIT_TOLERANCE),
                    lambda c, k: f"gives a quaternion (qw, qx, qy, qz) of norm {float(norm(c)[k]):.9f}, expected 1")


def _ok_has_position() -> tuple[RowCheck, ...]:
    # A row with status 'ok' carries a position; other rows hold NaN there.
    return tuple(RowCheck(name, lambda c, n=name: (c["status"] == "ok") & ~np.isfinite(c[n]),
                          lambda c, k: "is not finite although status is 'ok'") for name in ("x_m", "y_m", "z_m"))


# ----------------------------------------------------------------------------- the tables
def _f(name: str, **kw: Any) -> Column:
    return Column(name, "float64", **kw)


def _i(name: str, **kw: Any) -> Column:
    return Column(name, "int64", **kw)


_PI = dict(low=0.0, high=math.pi, high_open=True, range_text="[0, pi)")
_POSITIVE = dict(low=0.0, low_open=True)
_NONNEGATIVE = dict(low=0.0)
#: Largest pixel coordinate or semi-axis an ellipse table may hold: 1000 times a 1024 px image, far
#: beyond any image; larger values (1e300) are corrupt and would overflow the conic arithmetic.
MAX_PX = 1.0e6
_PX = dict(low=-MAX_PX, high=MAX_PX, range_text=f"is outside [-{MAX_PX:g}, {MAX_PX:g}] px (far beyond any image)")
_AXIS = dict(low=0.0, low_open=True, high=MAX_PX, high_text=f"exceeds {MAX_PX:g} px (far beyond any image)")
_ELLIPSE = (_f("x_px", **_PX), _f("y_px", **_PX), _f("a_px", **_AXIS), _f("b_px", **_AXIS), _f("theta_rad", **_PI))
_POSITION = (_f("x_m"), _f("y_m"), _f("z_m"))
_QUATERNION = (_f("qw"), _f("qx"), _f("qy"), _f("qz"))

POSES = TableSchema(
    "poses", "poses.parquet",
    (_i("image_id", low=0), Column("epoch_utc", "string", required=False), _f("et_s", required=False),
     *_POSITION, *_QUATERNION,
     _f("sun_x", required=False, nan=True), _f("sun_y", required=False, nan=True),
     _f("sun_z", required=False, nan=True),
     _f("solar_angle_deg", required=False, nan=True), _f("off_nadir_deg", required=False, nan=True),
     _f("altitude_m", required=False, nan=True)),
    unique=("image_id",), checks=(_above_moon(), _unit_quaternion(), _unit_sun()))

CATALOGUE = TableSchema(
    "catalogue", "catalogue.parquet",
    (_i("crater_id"), _f("lat_deg", low=-90.0, high=90.0, range_text="[-90, 90]"),
     _f("lon_deg", low=-180.0, low_open=True, high=180.0, range_text="(-180, 180]"),
     _f("a_m", **_POSITIVE), _f("b_m", **_POSITIVE), _f("theta_rad", **_PI), *_POSITION,
     _f("radius_m", **_POSITIVE), _f("rim_height_m")),
    unique=("crater_id",),
    checks=(_b_exceeds_a("a_m", "b_m"),
            RowCheck("radius_m", lambda c: ~(np.abs(c["radius_m"] - np.sqrt(c["x_m"] ** 2 + c["y_m"] ** 2
                                                                               + c["z_m"] ** 2)) < 1.0),
                     lambda c, k: "differs from |(x_m, y_m, z_m)| by more than 1 m"),
            RowCheck("rim_height_m", lambda c: ~(np.abs(c["radius_m"] - MOON_RADIUS_M - c["rim_height_m"]) < 1.0),
                     lambda c, k: f"differs from radius_m - {MOON_RADIUS_M:.0f} by more than 1 m")))

GT_ELLIPSES = TableSchema(
    "gt_ellipses", "gt_ellipses.parquet",
    # in_catalogue (issue 20): False for background craters of the moon world; absent in older
    # datasets, where every row is a catalogue crater. contrast: how plainly the rendered image shows
    # the crater (stella.geometry.visibility.label_contrast); NaN for labels made without images.
    (_i("image_id"), _i("crater_id"), *_ELLIPSE, Column("in_catalogue", "bool", required=False),
     _f("contrast", required=False, nan=True, low=0.0)),
    unique=("image_id", "crater_id"), checks=(_b_exceeds_a("a_px", "b_px"),))

DETECTIONS = TableSchema(
    "detections", "detections.parquet", (_i("image_id"), *_ELLIPSE, _f("score", required=False, low=0.0, high=1.0)),
    checks=(_b_exceeds_a("a_px", "b_px"),))

PRIORS = TableSchema(
    "priors", "priors.parquet",
    (_i("image_id"), *_POSITION, *_QUATERNION, _f("sigma_pos_m", **_NONNEGATIVE), _f("sigma_att_deg", **_NONNEGATIVE)),
    unique=("image_id",), checks=(_unit_quaternion(),))

_ESTIMATE_COLUMNS = (_i("image_id"), Column("method", "string"), Column("status", "string"),
                     *(dataclasses.replace(c, nan=True) for c in (*_POSITION, *_QUATERNION)),
                     _i("n_matches", low=0, required=False), _i("n_inliers", low=0, required=False),
                     _f("runtime_s", low=0.0, nan=True, required=False))
#: Per-pose 1-sigma uncertainties of the MAP PnC (issue 14): optional, NaN where no pose.
_ESTIMATE_SIGMAS = (_f("sigma_pos_m", low=0.0, nan=True, required=False),
                    _f("sigma_att_deg", low=0.0, nan=True, required=False),
                    _f("cid_runtime_s", low=0.0, nan=True, required=False))

ESTIMATES = TableSchema("estimates", "estimates.parquet", (*_ESTIMATE_COLUMNS, *_ESTIMATE_SIGMAS),
                        unique=("image_id", "method"), checks=(*_ok_has_position(), _finite_unit_quaternion()))

MATCHES = TableSchema(
    "matches", "estimates.matches.parquet",
    (_i("image_id"), _i("detection_index", low=0), _i("crater_id"), _f("residual_px", low=0.0, nan=True)),
    unique=("image_id", "detection_index"))

OD = TableSchema(
    "od", "od.parquet",
    (*_ESTIMATE_COLUMNS, _f("sigma_pos_m", nan=True, low=0.0), _f("et_s"), _f("fix_residual_m", nan=True),
     Column("is_outlier", "bool"), _f("gate_distance", nan=True)),
    unique=("image_id", "method"), checks=(*_ok_has_position(), _finite_unit_quaternion()))

#: Every boundary table, by name.
TABLES: dict[str, TableSchema] = {t.name: t for t in (POSES, CATALOGUE, GT_ELLIPSES, DETECTIONS, PRIORS, ESTIMATES,
                                                      MATCHES, OD)}

#: ``camera.json`` (a JSON object, not a table).
CAMERA = TableSchema("camera", "camera.json",
                     (_f("fx_px", **_POSITIVE), _f("fy_px", **_POSITIVE), _f("cx_px"), _f("cy_px"),
                      _i("width_px", low=1), _i("height_px", low=1)))


# ----------------------------------------------------------------------------- the validator
def _fail(source: Any, name: str, row: int | None, value: Any, problem: str) -> InputError:
    where = f"column '{name}'" if row is None else f"column '{name}', row {row}"
    what = problem if value is None else f"value {value!r} {problem}"
    return InputError(f"{source}: {where}: {what}")


def _plain(value: Any) -> Any:
    if isinstance(value, (np.floating, float)):
        return float(value)
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


def _type_ok(dtype: str, arrow_type: pa.DataType) -> bool:
    if dtype == "int64":
        return pa.types.is_integer(arrow_type)
    if dtype == "float64":
        return pa.types.is_floating(arrow_type) or pa.types.is_integer(arrow_type)
    if dtype == "string":
        return pa.types.is_string(arrow_type) or pa.types.is_large_string(arrow_type)
    if dtype == "bool":
        return pa.types.is_boolean(arrow_type)
    raise ValueError(f"unknown dtype {dtype!r}")


def _to_numpy(column: Column, data: pa.ChunkedArray) -> np.ndarray:
    if column.dtype == "int64":
        return np.asarray(data.to_numpy(zero_copy_only=False)).astype(np.int64)
    if column.dtype == "float64":
        return np.asarray(data.to_numpy(zero_copy_only=False), dtype=float)
    if column.dtype == "bool":
        return np.asarray(data.to_numpy(zero_copy_only=False), dtype=bool)
    return np.asarray(data.to_pylist(), dtype=object)


def check_values(column: Column, values: np.ndarray, source: Any, rows: np.ndarray | None = None) -> None:
    """Finiteness and range of one column's values (rows renumbered through ``rows`` if given).

    Parameters
    ----------
    column : Column
        The column's description (dtype, NaN allowed, range).
    values : numpy.ndarray of shape (N,)
        Its values (units as the column's).
    source : Any
        The file, named in the error.
    rows : numpy.ndarray of shape (N,), int, or None, optional
        The table row of each value (None: row ``k`` is value ``k``).

    Raises
    ------
    stella.errors.InputError
        For the first value that is infinite, NaN where the column allows none, or outside the range.
    """
    def row_of(k: int) -> int:
        return int(rows[k]) if rows is not None else int(k)

    if column.dtype == "float64":
        bad = np.isinf(values) | (np.isnan(values) & (not column.nan))
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise _fail(source, column.name, row_of(k), float(values[k]), "is not a finite number")
    if column.low is None and column.high is None:
        return
    if values.dtype == object:
        return
    with np.errstate(invalid="ignore"):
        bad = np.zeros(values.shape, dtype=bool)
        if column.low is not None:
            bad |= (values <= column.low) if column.low_open else (values < column.low)
        if column.high is not None:
            bad |= (values >= column.high) if column.high_open else (values > column.high)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise _fail(source, column.name, row_of(k), _plain(values[k]), _range_problem(column, values[k]))


def _range_problem(column: Column, value: Any) -> str:
    """How ``value`` breaks ``column``'s range; a column with a sanity ceiling (``high_text``) names
    the side that failed, so that 0 "must be positive" and 1e300 "exceeds ..."."""
    if column.high_text is None:
        return column.describe_range()
    if column.high is not None and (value >= column.high if column.high_open else value > column.high):
        return column.high_text
    return dataclasses.replace(column, high=None, range_text=None, high_text=None).describe_range()


def validate_table(table: pa.Table, schema: TableSchema, source: str | Path) -> dict[str, np.ndarray]:
    """Check ``table`` against ``schema``; return its schema columns as numpy arrays.

    Parameters
    ----------
    table : pyarrow.Table
        The table as read.
    schema : TableSchema
        One of :data:`TABLES`.
    source : str or pathlib.Path
        The file, named in every error.

    Returns
    -------
    dict
        Column name -> (N,) numpy array (int64, float64, bool, or object for strings), for
        every schema column present in the table.

    Raises
    ------
    InputError
        The first problem, one line: file, column, row, value, what is wrong.
    """
    for column in schema.columns:
        if column.required and column.name not in table.column_names:
            raise InputError(f"{source}: missing column '{column.name}'")
    out: dict[str, np.ndarray] = {}
    for column in schema.columns:
        if column.name not in table.column_names:
            continue
        data = table.column(column.name)
        if not _type_ok(column.dtype, data.type):
            raise InputError(f"{source}: column '{column.name}' has type {data.type}, expected {column.dtype}")
        if data.null_count:
            k = int(np.flatnonzero(np.asarray(data.is_null().to_numpy(zero_copy_only=False)))[0])
            raise _fail(source, column.name, k, None, "value is missing")
        values = _to_numpy(column, data)
        check_values(column, values, source)
        out[column.name] = values
    if schema.unique and table.num_rows:
        _check_unique(schema.unique, out, source)
    for check in schema.checks:
        if not all(n in out for n in check.needs):
            continue
        bad = np.asarray(check.bad(out), dtype=bool)
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise _fail(source, check.column, k, _plain(out[check.column][k]), check.problem(out, k))
    return out


def _check_unique(key: tuple[str, ...], columns: Mapping[str, np.ndarray], source: Any) -> None:
    if len(key) == 1:
        values = columns[key[0]]
        order = np.argsort(values, kind="stable")
        same = np.flatnonzero(values[order][1:] == values[order][:-1])
        if same.size:
            k = int(order[same[0] + 1])
            raise _fail(source, key[0], k, _plain(values[k]), "appears more than once")
        return
    seen: dict[tuple, int] = {}
    for k, row in enumerate(zip(*(columns[name].tolist() for name in key))):
        if row in seen:
            others = ", ".join(f"{n} {v!r}" for n, v in zip(key[1:], row[1:]))
            raise _fail(source, key[0], k, _plain(row[0]), f"appears more than once with {others} (row {seen[row]})")
        seen[row] = k


def check_known_ids(source: Any, column: str, values: np.ndarray, known: np.ndarray, known_source: Any,
                    what: str = "pose") -> None:
    """Every value of ``column`` must be one of ``known`` (e.g. image ids of the poses).

    Parameters
    ----------
    source : Any
        The file holding ``values``, named in the error.
    column : str
        Their column's name.
    values : numpy.ndarray of shape (N,)
        The ids to check.
    known : numpy.ndarray of shape (K,)
        The known ids.
    known_source : Any
        Where ``known`` came from (e.g. ``poses.parquet``), for the message.
    what : str, default "pose"
        What a known id has, for the message.

    Raises
    ------
    stella.errors.InputError
        For the first unknown id.
    """
    values = np.asarray(values)
    if values.size == 0:
        return
    bad = ~np.isin(values, np.asarray(known))
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise _fail(source, column, k, _plain(values[k]), f"has no {what} in {known_source}")


def validate_record(data: Any, schema: TableSchema, source: str | Path) -> dict[str, Any]:
    """Check a JSON object (e.g. ``camera.json``) against ``schema``; fields play the columns' part.

    Parameters
    ----------
    data : Any
        The parsed JSON (a mapping, if it is valid).
    schema : TableSchema
        The schema (e.g. :data:`CAMERA`).
    source : str or pathlib.Path
        The file, named in every error.

    Returns
    -------
    record : dict of str to Any
        The fields present, integers and floats converted to ``int`` and ``float``.

    Raises
    ------
    stella.errors.InputError
        For a non-mapping, a missing required field or a bad value.
    """
    if not isinstance(data, Mapping):
        raise InputError(f"{source}: expected a JSON object with {', '.join(schema.names)}")
    out: dict[str, Any] = {}
    for column in schema.columns:
        if column.name not in data:
            if column.required:
                raise InputError(f"{source}: missing field '{column.name}'")
            continue
        value = data[column.name]
        number = isinstance(value, (int, float)) and not isinstance(value, bool)
        if column.dtype == "int64" and not (isinstance(value, int) and not isinstance(value, bool)):
            if not (number and float(value).is_integer()):
                raise InputError(f"{source}: field '{column.name}', value {value!r}: expected an integer")
        if column.dtype in ("int64", "float64"):
            if not number or not math.isfinite(value):
                raise InputError(f"{source}: field '{column.name}', value {value!r}: is not a finite number")
            try:
                check_values(column, np.array([value], dtype=float), source)
            except InputError:
                raise InputError(f"{source}: field '{column.name}', value {value!r}: {column.describe_range()}") from None
            value = int(value) if column.dtype == "int64" else float(value)
        out[column.name] = value
    return out
