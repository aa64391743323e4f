"""Checkpoints: one dict of plain types, written atomically, read with ``weights_only=True``.

A training checkpoint holds ``model, optimizer, scheduler, scaler, epoch, config, metrics,
threshold, commit, dataset_manifest_sha256`` (docs/conventions.md ``checkpoints/NAME.pt``). An
exported checkpoint (:func:`export_checkpoint`) keeps only what inference needs, in half
precision. Nothing is ever unpickled: a file holding any Python object beyond tensors and plain
containers is refused with one line.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import math
import os
import pickle
import platform
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np
import torch

from stella.config import from_mapping, to_mapping
from stella.errors import ConfigError, InputError
from stella.geometry import canonical_ellipses
from stella.io import atomic_write_bytes, atomic_write_text, git_commit, no_space_error, read_json, sha256_file
from training.config import TrainConfig
from training.model import build_model, fold_batchnorm

CHECKPOINT_FORMAT = "stella-cda-1"
#: The ellipse parameters a calibration corrects, in the order of the detections schema.
ELLIPSE_BIAS_FIELDS = ("x_px", "y_px", "a_px", "b_px")
#: Largest ellipse correction (px) a checkpoint may hold. A calibration is the median error of
#: true positives (mask IoU > 0.5 with their crater), whose centres and axes lie within a fraction
#: of the crater's radius of the truth; most craters are under 20 px, so a median beyond this is a
#: broken detector or a damaged file, never a correction to apply to every crater.
MAX_ELLIPSE_BIAS_PX = 20.0
#: Fields every checkpoint written by ``train cda``, ``train calibrate`` and ``train export`` holds.
REQUIRED_FIELDS = ("model", "config", "threshold", "epoch")


@contextlib.contextmanager
def disk_full_as_input_error(path: str | Path) -> Iterator[None]:
    """Turn a full disk or quota (``ENOSPC``, ``EDQUOT``) while writing ``path`` into one line naming it
    (:func:`stella.io.no_space_error`), for writers that do not go through :mod:`stella.io`'s atomic
    writers (which already do, and remove their temporary file first).

    Parameters
    ----------
    path : str or pathlib.Path
        The file being written, named in the error.

    Yields
    ------
    None
        The body of the ``with`` block runs here.

    Raises
    ------
    stella.errors.InputError
        When the body fails with ``ENOSPC`` or ``EDQUOT``; any other ``OSError`` propagates unchanged.
    """
    try:
        yield
    except OSError as exc:
        error = no_space_error(path, exc)
        if error is None:
            raise
        raise error from None


def save_checkpoint(path: str | Path, checkpoint: dict[str, Any]) -> Path:
    """Write ``checkpoint`` atomically (a killed run never leaves a half-written file).

    Parameters
    ----------
    path : str or pathlib.Path
        The checkpoint file to write (``.pt``).
    checkpoint : dict of str to Any
        The checkpoint (plain types and tensors only, as :func:`make_checkpoint` builds it).

    Returns
    -------
    path : pathlib.Path
        The file written.

    Raises
    ------
    stella.errors.InputError
        When the disk or quota is full.
    """
    buffer = io.BytesIO()
    torch.save(checkpoint, buffer)
    with disk_full_as_input_error(path):
        return atomic_write_bytes(path, buffer.getvalue())


def _first_line(exc: BaseException) -> str:
    """The first line of an exception's message (its type when the message is empty)."""
    text = str(exc).strip()
    return (text.splitlines()[0] if text else type(exc).__name__)[:160]


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint with ``torch.load(..., weights_only=True)`` and check it field by field.

    Every problem is one :class:`InputError` naming the file and the field: an empty, text or
    truncated file, a pickled object, a missing or mistyped field, non-finite weights, a threshold
    outside [0, 1], an ellipse calibration that is not finite or beyond
    :data:`MAX_ELLIPSE_BIAS_PX` (:func:`validate_checkpoint`). Whether the weights fit the network
    of the config is :func:`detector_from_checkpoint`'s check (it builds the network).

    Parameters
    ----------
    path : str or pathlib.Path
        The checkpoint file.
    map_location : str or torch.device, default "cpu"
        Where the tensors are loaded (``torch.load``'s ``map_location``).

    Returns
    -------
    checkpoint : dict of str to Any
        The checked checkpoint.

    Raises
    ------
    stella.errors.InputError
        For a missing, empty, unreadable or refused file, or the first bad field.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: checkpoint not found")
    if path.stat().st_size == 0:
        raise InputError(f"{path}: empty file (0 bytes), not a torch checkpoint")
    with open(path, "rb") as handle:
        head = handle.read(4)
    # torch.save writes a zip archive; files of torch < 1.6 start with a pickle (protocol 2+).
    if not (head.startswith(b"PK\x03\x04") or head[:1] == b"\x80"):
        raise InputError(f"{path}: not a torch checkpoint (neither a zip archive nor a pickle: starts with "
                         f"{head!r}; a text file?)")
    try:
        checkpoint = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        if "weights only load failed" not in str(exc).lower():
            raise InputError(f"{path}: not a readable torch checkpoint ({_first_line(exc)})") from None
        raise InputError(f"{path}: refused: the checkpoint holds objects other than tensors and plain "
                         f"containers ({_first_line(exc)})") from None
    except Exception as exc:  # noqa: BLE001 -- any failure of the reader is a bad file (text, truncated, ...)
        raise InputError(f"{path}: not a readable torch checkpoint ({type(exc).__name__}: {_first_line(exc)}; "
                         "a text file or a damaged one?)") from None
    validate_checkpoint(checkpoint, path)
    return checkpoint


def _shown(value: Any) -> str:
    """A short rendering of a field's value for a one-line message."""
    if isinstance(value, torch.Tensor):
        return f"a {str(value.dtype).replace('torch.', '')} tensor of shape {tuple(value.shape)}"
    if isinstance(value, Mapping):
        return f"a mapping of {len(value)} keys"
    if isinstance(value, (list, tuple)):
        return f"a list of {len(value)}"
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _bad(path: str | Path, field: str, value: Any, problem: str) -> InputError:
    return InputError(f"{path}: field '{field}', value {_shown(value)}: {problem}")


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _check_number(path, field: str, value: Any, low: float = -math.inf, high: float = math.inf) -> float:
    """A finite real in [low, high], else the one-line error."""
    if not _is_number(value):
        raise _bad(path, field, value, "expected a number")
    if not math.isfinite(value):
        raise _bad(path, field, value, "must be finite")
    if not low <= value <= high:
        raise _bad(path, field, value, f"must lie in [{low:g}, {high:g}]")
    return float(value)


def _check_count(path, field: str, value: Any) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value < 0:
        raise _bad(path, field, value, "expected a whole number >= 0")
    return value


def _check_optional(path, checkpoint: Mapping, field: str, kinds: tuple[type, ...], expected: str) -> None:
    value = checkpoint.get(field)
    if value is not None and not isinstance(value, kinds):
        raise _bad(path, field, value, f"expected {expected} (or none)")


def validate_checkpoint(checkpoint: Any, path: str | Path = "checkpoint") -> TrainConfig:
    """Check a loaded checkpoint field by field; the training config it holds.

    Raises :class:`InputError` (``<path>: field '<name>', value <v>: <problem>``) at the first bad field.

    Parameters
    ----------
    checkpoint : Any
        What ``torch.load`` returned (a mapping, if it is a checkpoint).
    path : str or pathlib.Path, default "checkpoint"
        The file it was read from, named in the errors.

    Returns
    -------
    config : training.config.TrainConfig
        The training config stored in the checkpoint.

    Raises
    ------
    stella.errors.InputError
        At the first bad field.
    """
    if not isinstance(checkpoint, Mapping):
        raise InputError(f"{path}: value {_shown(checkpoint)}: not a `train cda` checkpoint (expected a mapping "
                         f"with {', '.join(REQUIRED_FIELDS)})")
    for name in REQUIRED_FIELDS:
        if name not in checkpoint:
            raise InputError(f"{path}: field '{name}': missing (not a `train cda` checkpoint)")
    fmt = checkpoint.get("format")
    if fmt is not None and fmt != CHECKPOINT_FORMAT:
        raise _bad(path, "format", fmt, f"not a {CHECKPOINT_FORMAT} checkpoint")
    _check_state_dict(path, checkpoint["model"])
    config = checkpoint_config(checkpoint, path)
    _check_number(path, "threshold", checkpoint["threshold"], 0.0, 1.0)
    _check_count(path, "epoch", checkpoint["epoch"])
    for name in ("optimizer", "scheduler", "scaler", "metrics"):
        _check_optional(path, checkpoint, name, (Mapping,), "a mapping")
    for name in ("commit", "dataset_manifest_sha256", "dataset_annotations_sha256"):
        _check_optional(path, checkpoint, name, (str,), "a string")
    _check_history(path, checkpoint.get("history"))
    metrics = checkpoint.get("metrics") or {}
    if metrics.get("val") is not None:
        _check_epoch_metrics(path, "metrics.val", metrics["val"])
    _check_ellipse_bias(path, checkpoint.get("ellipse_bias"))
    _check_threshold_source(path, checkpoint.get("threshold_source"), checkpoint["threshold"])
    return config


def _check_state_dict(path, state: Any) -> None:
    if not isinstance(state, Mapping) or not state:
        raise _bad(path, "model", state, "expected the network's state dict (parameter names -> tensors)")
    for name, tensor in state.items():
        if not isinstance(name, str) or not isinstance(tensor, torch.Tensor):
            raise _bad(path, f"model.{name}", tensor, "expected a tensor under a parameter name")
        if torch.is_floating_point(tensor):
            bad = int((~torch.isfinite(tensor)).sum())
            if bad:
                raise InputError(f"{path}: field 'model.{name}', value {bad} of {tensor.numel()} NaN or inf: "
                                 "the weights must be finite (a diverged or damaged network)")


def _check_epoch_metrics(path, field: str, metrics: Any) -> None:
    if not isinstance(metrics, Mapping):
        raise _bad(path, field, metrics, "expected a mapping of validation metrics")
    for key in ("precision", "recall", "f1", "threshold"):
        if key in metrics:
            _check_number(path, f"{field}.{key}", metrics[key], 0.0, 1.0)
    if "images" in metrics:
        _check_count(path, f"{field}.images", metrics["images"])


def _check_history(path, history: Any) -> None:
    """``history``: one ``{epoch, train: {loss...}, val: {precision, recall, f1, threshold...}}`` per epoch."""
    if history is None:
        return
    if not isinstance(history, list):
        raise _bad(path, "history", history, "expected a list of epoch records")
    for k, record in enumerate(history):
        if not isinstance(record, Mapping) or "epoch" not in record or "val" not in record:
            raise _bad(path, f"history[{k}]", record, "expected an epoch record with 'epoch' and 'val'")
        _check_count(path, f"history[{k}].epoch", record["epoch"])
        _check_epoch_metrics(path, f"history[{k}].val", record["val"])
        train = record.get("train", {})
        if not isinstance(train, Mapping) or not all(_is_number(v) for v in train.values()):
            raise _bad(path, f"history[{k}].train", train, "expected a mapping of loss values")
        for key in ("train_s", "val_s_per_image"):
            if key in record:
                _check_number(path, f"history[{k}].{key}", record[key], 0.0)


def _check_threshold_source(path, source: Any, threshold: float) -> None:
    """Where ``train threshold`` re-picked the threshold: ``dataset``, ``split``, ``images``, ``threshold``,
    ``previous``, ``precision``, ``recall``, ``f1``, ``f1_previous`` (None when not in the sweep)."""
    if source is None:
        return
    if not isinstance(source, Mapping):
        raise _bad(path, "threshold_source", source, "expected a mapping (dataset, split, images, threshold ...)")
    for key in ("dataset", "split"):
        if not isinstance(source.get(key), str):
            raise _bad(path, f"threshold_source.{key}", source.get(key), "expected a string")
    _check_count(path, "threshold_source.images", source.get("images"))
    for key in ("threshold", "previous", "precision", "recall", "f1"):
        _check_number(path, f"threshold_source.{key}", source.get(key), 0.0, 1.0)
    if source.get("f1_previous") is not None:
        _check_number(path, "threshold_source.f1_previous", source["f1_previous"], 0.0, 1.0)
    if float(source["threshold"]) != float(threshold):
        raise _bad(path, "threshold_source.threshold", source["threshold"],
                   f"is not the checkpoint's threshold {float(threshold):g} (a stale record: the threshold was "
                   "changed by hand; remove threshold_source, or rerun train threshold on the file before)")


def _check_ellipse_bias(path, bias: Any) -> None:
    """The ellipse calibration of ``train calibrate`` (:func:`ellipse_offsets` reads it)."""
    if bias is None:
        return
    if not isinstance(bias, Mapping):
        raise _bad(path, "ellipse_bias", bias, "expected a mapping with x_px, y_px, a_px, b_px")
    limit = MAX_ELLIPSE_BIAS_PX
    for key in ELLIPSE_BIAS_FIELDS:
        if key in bias:
            _check_number(path, f"ellipse_bias.{key}", bias[key], -limit, limit)
    if "threshold" in bias:
        _check_number(path, "ellipse_bias.threshold", bias["threshold"], 0.0, 1.0)
    if "match_iou" in bias:  # train calibrate's --match-iou, in (0, 0.95]
        if _check_number(path, "ellipse_bias.match_iou", bias["match_iou"], 0.0, 0.95) <= 0.0:
            raise _bad(path, "ellipse_bias.match_iou", bias["match_iou"], "must be above 0")
    for key in ("true_positives", "images"):
        if key in bias:
            _check_count(path, f"ellipse_bias.{key}", bias[key])
    for key in ("dataset", "split", "labels"):
        if key in bias and not isinstance(bias[key], str):
            raise _bad(path, f"ellipse_bias.{key}", bias[key], "expected a string")
    _check_bias_table(path, bias.get("by_solar_angle"), "by_solar_angle", "edges_deg", (0.0, 180.0),
                      ("along_sun_px", "across_sun_px", "a_px", "b_px"), "solar-angle")
    _check_bias_table(path, bias.get("by_size"), "by_size", "edges_px", (0.0, math.inf),
                      ("x_px", "y_px", "along_sun_px", "across_sun_px", "a_px", "b_px"), "size")


def _check_bias_table(path, table: Any, name: str, edges_key: str, edge_range: tuple[float, float],
                      columns: tuple[str, ...], kind: str) -> None:
    """One binned part of the ellipse calibration: increasing edges, one bounded value per bin and column."""
    if table is None:
        return
    where = f"ellipse_bias.{name}"
    if not isinstance(table, Mapping):
        raise _bad(path, where, table, "expected a mapping of per-bin lists")
    edges = table.get(edges_key)
    if not isinstance(edges, list) or len(edges) < 2:
        raise _bad(path, f"{where}.{edges_key}", edges, "expected a list of at least 2 bin edges")
    values = [_check_number(path, f"{where}.{edges_key}[{k}]", e, *edge_range) for k, e in enumerate(edges)]
    if any(b <= a for a, b in zip(values, values[1:])):
        raise _bad(path, f"{where}.{edges_key}", edges, "the bin edges must increase")
    bins = len(edges) - 1
    for key in (*columns, "true_positives"):
        column = table.get(key)
        if not isinstance(column, list) or len(column) != bins:
            raise _bad(path, f"{where}.{key}", column, f"expected one value per {kind} bin ({bins})")
        for k, value in enumerate(column):
            if key == "true_positives":
                _check_count(path, f"{where}.{key}[{k}]", value)
            else:
                _check_number(path, f"{where}.{key}[{k}]", value, -MAX_ELLIPSE_BIAS_PX, MAX_ELLIPSE_BIAS_PX)


def checkpoint_config(checkpoint: dict[str, Any], source: str | Path = "checkpoint") -> TrainConfig:
    """The training config stored in a checkpoint (checked: a bad field is named ``config.<field>``).

    Parameters
    ----------
    checkpoint : dict of str to Any
        The checkpoint; its ``config`` field holds the resolved config as a mapping.
    source : str or pathlib.Path, default "checkpoint"
        The checkpoint's file, named in the errors.

    Returns
    -------
    config : training.config.TrainConfig
        The config, validated.

    Raises
    ------
    stella.errors.InputError
        When ``config`` is missing, not a mapping, or has a bad field.
    """
    mapping = checkpoint.get("config") if isinstance(checkpoint, Mapping) else None
    if not isinstance(mapping, Mapping):
        raise _bad(source, "config", mapping, "expected the resolved training config (a mapping)")
    try:
        return from_mapping(TrainConfig, mapping, source=str(source), prefix="config.")
    except ConfigError as exc:
        message = str(exc)
        lead = "field '"
        if message.startswith(lead):  # a validate() message: name the checkpoint and the section
            message = f"{source}: {lead}config.{message[len(lead):]}"
        raise InputError(message) from None


def check_state_fits(state: Mapping[str, torch.Tensor], model: torch.nn.Module, path: str | Path = "checkpoint") -> None:
    """Every key, shape and kind (floating or integer) of ``state`` is that of ``model``'s state dict.

    A difference is one :class:`InputError` naming the first parameter that differs.

    Parameters
    ----------
    state : Mapping of str to torch.Tensor
        The checkpoint's weights (parameter name to tensor).
    model : torch.nn.Module
        The network they must fit.
    path : str or pathlib.Path, default "checkpoint"
        The checkpoint's file, named in the error.

    Raises
    ------
    stella.errors.InputError
        At the first missing, unexpected or mis-shaped parameter.
    """
    expected = model.state_dict()
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    problem = "the weights do not fit the network of its config"
    if missing:
        raise InputError(f"{path}: field 'model.{missing[0]}': missing ({len(missing)} parameters of the "
                         f"network are missing): {problem}")
    if unexpected:
        raise InputError(f"{path}: field 'model.{unexpected[0]}': not a parameter of the network "
                         f"({len(unexpected)} such): {problem}")
    for name, reference in expected.items():
        tensor = state[name]
        if tuple(tensor.shape) != tuple(reference.shape) or \
                torch.is_floating_point(tensor) != torch.is_floating_point(reference):
            raise _bad(path, f"model.{name}", tensor, f"{problem} (expected a {str(reference.dtype)[6:]} tensor "
                       f"of shape {tuple(reference.shape)})")


def detector_from_checkpoint(checkpoint: dict[str, Any], path: str | Path = "checkpoint") -> torch.nn.Module:
    """The network of a checkpoint's config with its weights loaded (float32, CPU, eval mode);
    the weights checked against it first (:func:`check_state_fits`).

    Parameters
    ----------
    checkpoint : dict of str to Any
        A checkpoint already read by :func:`load_checkpoint`.
    path : str or pathlib.Path, default "checkpoint"
        Its file, named in the errors.

    Returns
    -------
    model : torch.nn.Module
        The Mask R-CNN detector (:func:`training.model.build_model`), in eval mode.

    Raises
    ------
    stella.errors.InputError
        When the config is bad or the weights do not fit its network.
    """
    config = checkpoint_config(checkpoint, path)
    model = build_model(config.model, load_imagenet=False)
    state = checkpoint["model"]
    check_state_fits(state, model, path)
    model.load_state_dict({k: (v.float() if torch.is_floating_point(v) else v) for k, v in state.items()}, strict=True)
    return model.eval()


def make_checkpoint(model: torch.nn.Module, optimizer: torch.optim.Optimizer | None, scheduler: Any,
                    scaler: Any, epoch: int, config: TrainConfig, metrics: dict, threshold: float,
                    dataset_hash: str | None, history: list | None = None,
                    commit: str | None = None, annotations_hash: str | None = None) -> dict[str, Any]:
    """The checkpoint dict (plain types and tensors only); ``commit``: the code's commit when the run
    started (default: the current one); ``dataset_hash`` and ``annotations_hash``: sha256 of the
    dataset's manifest.json and annotations.json (``--resume`` refuses another dataset).

    Parameters
    ----------
    model : torch.nn.Module
        The network (a ``DistributedDataParallel`` wrapper is unwrapped through ``.module``).
    optimizer : torch.optim.Optimizer or None
        Its state is stored (None: none).
    scheduler : Any
        The learning-rate scheduler (anything with ``state_dict()``), or None.
    scaler : Any
        The mixed-precision gradient scaler (anything with ``state_dict()``), or None.
    epoch : int
        The epoch just finished, counted from 0.
    config : training.config.TrainConfig
        The run's resolved config (stored as a mapping).
    metrics : dict
        The epoch's validation metrics (``{"val": best, "val_sweep": sweep}``).
    threshold : float
        The confidence threshold of best validation F1, in [0, 1].
    dataset_hash : str or None
        sha256 (hex) of the dataset's manifest.json.
    history : list or None, optional
        One record per epoch so far (None: empty).
    commit : str or None, optional
        The code's commit (None: :func:`stella.io.git_commit`).
    annotations_hash : str or None, optional
        sha256 (hex) of the dataset's annotations.json.

    Returns
    -------
    checkpoint : dict of str to Any
        The fields of docs/conventions.md ``checkpoints/NAME.pt``.
    """
    module = model.module if hasattr(model, "module") else model
    return {
        "format": CHECKPOINT_FORMAT,
        "model": module.state_dict(),
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "scheduler": scheduler.state_dict() if scheduler is not None else None,
        "scaler": scaler.state_dict() if scaler is not None else None,
        "epoch": int(epoch),
        "config": to_mapping(config),
        "metrics": metrics,
        "threshold": float(threshold),
        "commit": commit if commit is not None else git_commit(),
        "dataset_manifest_sha256": dataset_hash,
        "dataset_annotations_sha256": annotations_hash,
        "history": history or [],
    }


def slim_checkpoint(checkpoint: dict[str, Any], half: bool = True, source: str | Path = "checkpoint") -> dict[str, Any]:
    """What inference needs of a checkpoint (model, config, metrics, threshold, provenance), half precision.

    Weights beyond float16's range (which would turn into inf) are refused, naming the parameter.

    Parameters
    ----------
    checkpoint : dict of str to Any
        A full checkpoint, already checked.
    half : bool, default True
        Store floating weights as float16 (False: keep their type).
    source : str or pathlib.Path, default "checkpoint"
        The checkpoint's file, named in the errors.

    Returns
    -------
    slim : dict of str to Any
        The checkpoint without ``optimizer``, ``scheduler`` and ``scaler``.

    Raises
    ------
    stella.errors.InputError
        When a weight is not finite in half precision.
    """
    state = {k: (v.half() if half and torch.is_floating_point(v) else v) for k, v in checkpoint["model"].items()}
    try:
        _check_state_dict(source, state)
    except InputError as exc:
        raise InputError(f"{exc} (in half precision: pass the full checkpoint's weights within float16's range)") \
            from None
    slim = {k: v for k, v in checkpoint.items() if k not in ("optimizer", "scheduler", "scaler", "model")}
    slim["model"] = state
    return slim


def checkpoint_bytes(checkpoint: dict[str, Any]) -> bytes:
    """The bytes :func:`save_checkpoint` writes.

    Parameters
    ----------
    checkpoint : dict of str to Any
        The checkpoint to serialise (``torch.save``).

    Returns
    -------
    data : bytes
        The serialised checkpoint.
    """
    buffer = io.BytesIO()
    torch.save(checkpoint, buffer)
    return buffer.getvalue()


def export_checkpoint(source: str | Path, destination: str | Path, half: bool = True) -> Path:
    """Keep what inference needs (model, config, metrics, threshold, provenance), half precision.

    The source is checked first (every field, and its weights against the network of its config).

    Parameters
    ----------
    source : str or pathlib.Path
        The training checkpoint to read.
    destination : str or pathlib.Path
        The slim checkpoint to write.
    half : bool, default True
        Store floating weights as float16.

    Returns
    -------
    path : pathlib.Path
        The file written.

    Raises
    ------
    stella.errors.InputError
        For a bad source checkpoint or a full disk.
    """
    checkpoint = load_checkpoint(source)
    detector_from_checkpoint(checkpoint, source)
    return save_checkpoint(destination, slim_checkpoint(checkpoint, half, source))


def ellipse_bias(checkpoint: dict[str, Any]) -> np.ndarray:
    """The constant part of a checkpoint's ellipse calibration, ``[x, y, a, b]`` px (zeros when none).

    ``train calibrate`` measures it: the median error (fitted minus true) of the detector's
    true-positive ellipses on a calibration split. :func:`ellipse_offsets` adds the part that
    follows the Sun.

    Parameters
    ----------
    checkpoint : dict of str to Any
        The checkpoint; its optional ``ellipse_bias`` field holds the calibration.

    Returns
    -------
    bias : numpy.ndarray of shape (4,)
        ``[x, y, a, b]`` corrections, px, image frame.
    """
    bias = checkpoint.get("ellipse_bias") or {}
    return np.array([float(bias.get(k, 0.0)) for k in ELLIPSE_BIAS_FIELDS])


def ellipse_offsets(checkpoint: dict[str, Any], sun: tuple[float, float, float] | None = None) -> np.ndarray:
    """What to subtract from one image's ellipses, ``[x, y, a, b]`` px.

    The constant part (:func:`ellipse_bias`), plus, when the calibration has a ``by_solar_angle``
    table and the image's Sun is known (``sun = (ux, uy, solar_angle_deg)``: the unit direction
    towards the Sun in the image, +x right, +y down, and the Sun's angle from the zenith at the
    boresight), the median along-Sun and across-Sun centre errors and axis errors of the
    calibration craters seen under the same Sun angle. Low Suns shift masks towards the lit rim;
    a constant cannot follow that.

    Parameters
    ----------
    checkpoint : dict of str to Any
        The checkpoint holding the calibration (``ellipse_bias``).
    sun : tuple of (float, float, float) or None, optional
        ``(ux, uy, solar_angle_deg)`` as above: a unit vector in the image frame (dimensionless) and
        an angle in degrees; None or non-finite: the constant part only.

    Returns
    -------
    offsets : numpy.ndarray of shape (4,)
        ``[x, y, a, b]`` to subtract, px, image frame.
    """
    offsets = ellipse_bias(checkpoint)
    table = (checkpoint.get("ellipse_bias") or {}).get("by_solar_angle")
    if not table or sun is None or not np.all(np.isfinite(sun)):
        return offsets
    ux, uy, solar = (float(v) for v in sun)
    edges = np.asarray(table["edges_deg"], dtype=float)
    k = int(np.searchsorted(edges, solar, side="right")) - 1
    if not 0 <= k < edges.size - 1:
        return offsets
    along, across = float(table["along_sun_px"][k]), float(table["across_sun_px"][k])
    return offsets + np.array([along * ux - across * uy, along * uy + across * ux,
                               float(table["a_px"][k]), float(table["b_px"][k])])


def image_offsets(checkpoint: dict[str, Any], sun: tuple[float, float, float] | None = None) -> np.ndarray:
    """Everything one image's ellipses get subtracted: :func:`ellipse_offsets`, by crater size where
    the calibration has a ``by_size`` table.

    Parameters
    ----------
    checkpoint : dict of str to Any
        The checkpoint holding the calibration (``ellipse_bias``).
    sun : tuple of (float, float, float) or None, optional
        As :func:`ellipse_offsets`.

    Returns
    -------
    offsets : numpy.ndarray of shape (4,) or (K, 5)
        ``[x, y, a, b]`` px without a size table; with one, a row ``[a_min_px, x, y, a, b]`` per
        size bin (increasing ``a_min_px``, the first 0): an ellipse whose fitted semi-major axis is
        at least ``a_min_px`` and below the next row's gets that row (:func:`apply_ellipse_bias`).
        A size row's centre part is its along/across-Sun error turned into the image where the
        image's Sun is known, else its image-frame error.
    """
    offsets = ellipse_offsets(checkpoint, sun)
    table = (checkpoint.get("ellipse_bias") or {}).get("by_size")
    if not table:
        return offsets
    lit = sun is not None and bool(np.all(np.isfinite(sun)))
    ux, uy = (float(sun[0]), float(sun[1])) if lit else (0.0, 0.0)
    edges = [float(e) for e in table["edges_px"]]
    rows = [[0.0, *offsets]]  # below the first edge: no size row
    for k, lo in enumerate(edges[:-1]):
        if lit:
            along, across = float(table["along_sun_px"][k]), float(table["across_sun_px"][k])
            centre = [along * ux - across * uy, along * uy + across * ux]
        else:
            centre = [float(table["x_px"][k]), float(table["y_px"][k])]
        rows.append([lo, *(offsets + np.array([*centre, float(table["a_px"][k]), float(table["b_px"][k])]))])
    rows.append([edges[-1], *offsets])  # beyond the last edge: none either
    return np.array(rows, dtype=float)


def apply_ellipse_bias(ellipses: np.ndarray, bias: np.ndarray) -> np.ndarray:
    """Ellipses (N, 5) ``[x, y, a, b, theta]`` with a calibration ``[x, y, a, b]`` subtracted.

    Axes stay positive and ordered: where the correction leaves ``b > a`` the two swap and the
    angle turns by pi/2.

    Parameters
    ----------
    ellipses : numpy.ndarray of shape (N, 5)
        ``[x_px, y_px, a_px, b_px, theta_rad]`` in the image frame (px, radians).
    bias : numpy.ndarray of shape (4,) or (K, 5)
        ``[x, y, a, b]`` to subtract, px (:func:`ellipse_offsets`), or one row ``[a_min_px, x, y,
        a, b]`` per size bin (:func:`image_offsets`), chosen by each ellipse's own semi-major axis.

    Returns
    -------
    ellipses : numpy.ndarray of shape (N, 5)
        The corrected ellipses, a new array.
    """
    out = np.array(ellipses, dtype=float, copy=True).reshape(-1, 5)
    bias = np.asarray(bias, dtype=float)
    if bias.ndim == 2:
        row = np.clip(np.searchsorted(bias[:, 0], out[:, 2], side="right") - 1, 0, bias.shape[0] - 1)
        shift = bias[row, 1:]
    else:
        shift = bias.reshape(1, 4)
    if not np.any(shift):
        return out
    out[:, :4] -= shift
    return canonical_ellipses(out, min_axis_px=1e-3)


def load_detector(path: str | Path, device: str | torch.device = "cpu",
                  fold: bool = True) -> tuple[torch.nn.Module, dict[str, Any]]:
    """The detector of a checkpoint, in eval mode on ``device`` (float32), and the checkpoint.

    Parameters
    ----------
    path : str or pathlib.Path
        The checkpoint file.
    device : str or torch.device, default "cpu"
        Where the network is moved.
    fold : bool, default True
        Fold the backbone's batch norms into its convolutions (:func:`training.model.fold_batchnorm`:
        the same detections, about half the backbone's time); False keeps the checkpoint's layout
        (a network to train or save).

    Returns
    -------
    model : torch.nn.Module
        The detector, eval mode.
    checkpoint : dict of str to Any
        The checked checkpoint.

    Raises
    ------
    stella.errors.InputError
        For a bad checkpoint (:func:`load_checkpoint`, :func:`detector_from_checkpoint`).
    """
    checkpoint = load_checkpoint(path)
    model = detector_from_checkpoint(checkpoint, path)
    model.to(device).eval()
    if fold:
        fold_batchnorm(model)
    return model, checkpoint


def read_run_folder(run_dir: str | Path | None) -> tuple[dict[str, Any], list | None]:
    """``(manifest, history)`` of a ``train cda`` run folder (``{}`` / None where absent), checked.

    Parameters
    ----------
    run_dir : str or pathlib.Path or None
        The run folder holding ``manifest.json`` and ``history.json`` (None: neither).

    Returns
    -------
    manifest : dict of str to Any
        The run's manifest (``{}`` when absent).
    history : list or None
        One record per epoch (None when absent).

    Raises
    ------
    stella.errors.InputError
        For a malformed manifest or history.
    """
    if run_dir is None:
        return {}, None
    manifest: dict[str, Any] = {}
    path = Path(run_dir) / "manifest.json"
    if path.is_file():
        manifest = read_json(path)
        if not isinstance(manifest, Mapping) or not isinstance(manifest.get("counts", {}), Mapping):
            raise InputError(f"{path}: expected the run's manifest (a mapping with 'counts')")
    history = None
    path = Path(run_dir) / "history.json"
    if path.is_file():  # the whole run, past the chosen epoch
        history = read_json(path)
        _check_history(path, history)
    return dict(manifest), history


TABLE3_FIELDS = ("precision", "recall", "f1", "detections_per_image", "true_positives_per_image")


def read_test_metrics(paths: Sequence[str | Path]) -> dict[str, dict[str, float]]:
    """The ``table3`` of each ``train evaluate`` JSON, by set name (the folder of a ``cda_metrics.json``,
    else the file's stem); every number checked, a name given twice refused.

    Parameters
    ----------
    paths : Sequence of str or pathlib.Path
        The ``train evaluate`` metrics files.

    Returns
    -------
    tables : dict of str to dict of str to float
        Set name to :data:`TABLE3_FIELDS` values (precision, recall, F1 in [0, 1]; counts per image).

    Raises
    ------
    stella.errors.InputError
        For a file without a valid ``table3`` or a set name given twice.
    """
    tables: dict[str, dict[str, float]] = {}
    for path in (Path(p) for p in paths):
        report = read_json(path)
        table = report.get("table3") if isinstance(report, Mapping) else None
        if not isinstance(table, Mapping):
            raise _bad(path, "table3", table, "missing or not a mapping (not a `train evaluate` metrics file)")
        for key in TABLE3_FIELDS:
            if key not in table:
                raise InputError(f"{path}: field 'table3.{key}': missing")
            high = 1.0 if key in ("precision", "recall", "f1") else math.inf
            _check_number(path, f"table3.{key}", table[key], 0.0, high)
        name = path.parent.name if path.stem == "cda_metrics" else path.stem
        if name in tables:
            raise InputError(f"--test-metrics, {str(path)!r}: a second set named '{name}' (name the files apart)")
        tables[name] = {key: float(table[key]) for key in TABLE3_FIELDS}
    return tables


def model_card(checkpoint_path: str | Path, run_dir: str | Path | None = None, test_metrics: dict | None = None,
               hardware: str | None = None, notes: str = "") -> str:
    """The model card (markdown) of an exported checkpoint: data, training, metrics, threshold.

    Parameters
    ----------
    checkpoint_path : str or pathlib.Path
        The exported checkpoint.
    run_dir : str or pathlib.Path or None, optional
        Its ``train cda`` run folder (:func:`read_run_folder`).
    test_metrics : dict or None, optional
        Test metrics by set name (:func:`read_test_metrics`).
    hardware : str or None, optional
        The training hardware, in words (None: this machine's CPU).
    notes : str, optional
        Markdown appended at the end.

    Returns
    -------
    text : str
        The card, markdown.
    """
    checkpoint = load_checkpoint(checkpoint_path)
    manifest, history = read_run_folder(run_dir)
    return card_text(checkpoint, Path(checkpoint_path).name, sha256_file(checkpoint_path),
                     Path(checkpoint_path).stat().st_size, manifest, history, test_metrics, hardware, notes)


def card_text(checkpoint: dict[str, Any], name: str, sha256: str, size_bytes: int, manifest: dict[str, Any],
              history: list | None = None, test_metrics: dict | None = None, hardware: str | None = None,
              notes: str = "") -> str:
    """The model card of a checkpoint (already checked) whose file is ``name`` (``sha256``, ``size_bytes``).

    Parameters
    ----------
    checkpoint : dict of str to Any
        The checkpoint, already checked.
    name : str
        The checkpoint's file name.
    sha256 : str
        The file's sha256, hex.
    size_bytes : int
        The file's size, bytes.
    manifest : dict of str to Any
        The run's manifest (:func:`read_run_folder`; ``{}`` when absent).
    history : list or None, optional
        One record per epoch (None: the checkpoint's own ``history``).
    test_metrics : dict or None, optional
        Test metrics by set name (:func:`read_test_metrics`).
    hardware : str or None, optional
        The training hardware, in words (None: this machine's CPU).
    notes : str, optional
        Markdown appended at the end.

    Returns
    -------
    text : str
        The card, markdown, ending in a newline.
    """
    history = history if history is not None else checkpoint.get("history") or []
    config = checkpoint["config"]
    val = (checkpoint.get("metrics") or {}).get("val") or {}
    train_s = sum(h.get("train_s", 0.0) for h in history)
    hardware = hardware or (f"{platform.machine()} CPU, {os.cpu_count()} cores, torch threads "
                            f"{config.get('threads')}")
    counts = manifest.get("counts") or {}
    lines = [f"# Crater detector `{name}`", "",
             "Mask R-CNN on a MobileNetV2-FPN (strides 4-32), trained with `train cda` (training/).", "",
             "| | |", "|---|---|",
             f"| file sha256 | `{sha256}` |",
             f"| size | {size_bytes / 1e6:.1f} MB (half precision) |",
             f"| training config | `{config.get('name')}` (resolved config inside the checkpoint) |",
             f"| dataset | `{manifest.get('dataset', '?')}` |",
             f"| dataset manifest sha256 | `{checkpoint.get('dataset_manifest_sha256')}` |",
             f"| training images / samples per epoch | {counts.get('train_images', '?')} / "
             f"{counts.get('samples_per_epoch', '?')} "
             f"({(config.get('data') or {}).get('crop_px')} px crops) |",
             f"| epochs run / chosen epoch (best validation F1) | {len(history)} of {config.get('epochs')} / "
             f"{checkpoint['epoch'] + 1} |",
             f"| hardware | {hardware} |",
             f"| training wall time | {train_s / 60:.1f} min of training steps, "
             f"{sum(h.get('val_s_per_image', 0) * (val.get('images') or 0) for h in history) / 60:.1f} min of "
             "validation |",
             f"| confidence threshold | {_threshold_text(checkpoint)} |",
             f"| ellipse calibration | {_calibration_text(checkpoint)} |",
             f"| commit | `{checkpoint.get('commit')}` |", "",
             "## Validation per epoch", "", "| epoch | loss | precision | recall | F1 | threshold |",
             "|---|---|---|---|---|---|"]
    for h in history:
        v = {key: h["val"].get(key, float("nan")) for key in ("precision", "recall", "f1", "threshold")}
        lines.append(f"| {h['epoch'] + 1} | {(h.get('train') or {}).get('loss', float('nan')):.3f} | {v['precision']:.3f} | "
                     f"{v['recall']:.3f} | {v['f1']:.3f} | {v['threshold']:.2f} |")
    if test_metrics:
        lines += ["", "## Test metrics", "", "| set | precision | recall | F1 | detections / image | "
                  "true positives / image |", "|---|---|---|---|---|---|"]
        for set_name, t in test_metrics.items():
            lines.append(f"| {set_name} | {t['precision']:.3f} | {t['recall']:.3f} | {t['f1']:.3f} | "
                         f"{t['detections_per_image']:.2f} | {t['true_positives_per_image']:.2f} |")
    if notes:
        lines += ["", notes]
    return "\n".join(lines) + "\n"


def _threshold_text(checkpoint: dict[str, Any]) -> str:
    source = checkpoint.get("threshold_source")
    if not source:
        return f"{checkpoint['threshold']:.2f} (best validation F1)"
    at_previous = ("" if source.get("f1_previous") is None else f", F1 {source['f1_previous']:.3f} there")
    return (f"{checkpoint['threshold']:.2f} (best F1 {source['f1']:.3f}, P {source['precision']:.3f}, "
            f"R {source['recall']:.3f}, on `{source['dataset']}`, split {source['split']}, {source['images']} images, "
            f"re-picked by `train threshold` from {source['previous']:.2f}{at_previous})")


def _calibration_text(checkpoint: dict[str, Any]) -> str:
    bias = checkpoint.get("ellipse_bias")
    if not bias:
        return "none"
    values = ", ".join(f"{k[0]} {bias.get(k, 0.0):+.3f}" for k in ELLIPSE_BIAS_FIELDS)
    of = {"catalogue": " of catalogue craters", "all": " (catalogue and background craters)"}.get(bias.get("labels"), "")
    text = (f"{values} px subtracted (median error of {bias.get('true_positives')} true positives{of} on "
            f"`{bias.get('dataset')}`, split {bias.get('split')}, at threshold {bias.get('threshold', float('nan')):.2f}"
            f"{', mask IoU > %g' % bias['match_iou'] if 'match_iou' in bias else ''})")
    table = bias.get("by_solar_angle")
    if table:
        edges = table["edges_deg"]
        rows = "; ".join(f"{edges[k]:g}-{edges[k + 1]:g} deg: along {table['along_sun_px'][k]:+.2f}, across "
                         f"{table['across_sun_px'][k]:+.2f}, a {table['a_px'][k]:+.2f}, b {table['b_px'][k]:+.2f} "
                         f"({table['true_positives'][k]})" for k in range(len(edges) - 1) if table['true_positives'][k])
        text += f"; and by solar angle, px (true positives): {rows}"
    table = bias.get("by_size")
    if table:
        edges = table["edges_px"]
        rows = "; ".join(f"a {edges[k]:g}-{edges[k + 1]:g} px: along {table['along_sun_px'][k]:+.2f}, across "
                         f"{table['across_sun_px'][k]:+.2f} (x {table['x_px'][k]:+.2f}, y {table['y_px'][k]:+.2f} "
                         f"without a Sun), a {table['a_px'][k]:+.2f}, b {table['b_px'][k]:+.2f} "
                         f"({table['true_positives'][k]})"
                         for k in range(len(edges) - 1) if table['true_positives'][k])
        text += f"; and by the fit's semi-major axis, px (true positives): {rows}"
    return text


def export_with_card(source: str | Path, destination: str | Path, card: bool = True,
                     test_metrics: Sequence[str | Path] = (), half: bool = True) -> list[Path]:
    """``train export``: the slim checkpoint ``destination`` and (``card``) its model card ``NAME.md``.

    Everything is read and checked before anything is written: the source checkpoint field by
    field and against the network of its config, its run folder's ``manifest.json`` and
    ``history.json``, each ``test_metrics`` file; then both files are composed in memory and
    written atomically, the card last (a card that cannot be written takes the new checkpoint
    with it). Returns the paths written.

    Parameters
    ----------
    source : str or pathlib.Path
        The training checkpoint; its folder is the run folder.
    destination : str or pathlib.Path
        The slim checkpoint to write; the card goes beside it with the suffix ``.md``.
    card : bool, default True
        Write the model card too.
    test_metrics : Sequence of str or pathlib.Path, optional
        ``train evaluate`` metrics files for the card's test table.
    half : bool, default True
        Store floating weights as float16.

    Returns
    -------
    paths : list of pathlib.Path
        The checkpoint, then the card when written.

    Raises
    ------
    stella.errors.InputError
        For a bad input or a full disk.
    """
    source, destination = Path(source), Path(destination)
    checkpoint = load_checkpoint(source)
    detector_from_checkpoint(checkpoint, source)
    slim = slim_checkpoint(checkpoint, half, source)
    data = checkpoint_bytes(slim)
    text = None
    if card:
        tests = read_test_metrics(test_metrics)
        manifest, history = read_run_folder(source.parent)
        text = card_text(slim, destination.name, hashlib.sha256(data).hexdigest(), len(data), manifest, history, tests)
    with disk_full_as_input_error(destination):
        atomic_write_bytes(destination, data)
    if text is None:
        return [destination]
    card_path = destination.with_suffix(".md")
    try:
        with disk_full_as_input_error(card_path):
            atomic_write_text(card_path, text)
    except BaseException:
        destination.unlink(missing_ok=True)
        raise
    return [destination, card_path]
