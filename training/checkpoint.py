"""Checkpoints: one dict of plain types, written atomically, read with ``weights_only=True``.

A training checkpoint holds ``model, optimizer, scheduler, scaler, epoch, config, metrics,
threshold, commit, dataset_manifest_sha256`` (CONVENTIONS.md ``checkpoints/NAME.pt``). An
exported checkpoint (:func:`export_checkpoint`) keeps only what inference needs, in half
precision. Nothing is ever unpickled: a file holding any Python object beyond tensors and plain
containers is refused with one line.
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stella.config import from_mapping, to_mapping
from stella.errors import InputError
from stella.io import atomic_write_bytes, git_commit
from stella.simulate import canonical_ellipses
from training.config import ModelConfig, TrainConfig
from training.model import build_model

CHECKPOINT_FORMAT = "stella-cda-1"
#: The ellipse parameters a calibration corrects, in the order of the detections schema.
ELLIPSE_BIAS_FIELDS = ("x_px", "y_px", "a_px", "b_px")


def save_checkpoint(path: str | Path, checkpoint: dict[str, Any]) -> Path:
    """Write ``checkpoint`` atomically (a killed run never leaves a half-written file)."""
    buffer = io.BytesIO()
    torch.save(checkpoint, buffer)
    return atomic_write_bytes(path, buffer.getvalue())


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint with ``torch.load(..., weights_only=True)``; bad files give one line."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: checkpoint not found")
    try:
        checkpoint = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(f"{path}: refused: the checkpoint holds objects other than tensors and plain "
                         f"containers ({first[:160]})") from None
    except (RuntimeError, EOFError, OSError, ValueError) as exc:
        raise InputError(f"{path}: not a readable torch checkpoint ({str(exc).splitlines()[0][:160]})") from None
    if not isinstance(checkpoint, dict) or "model" not in checkpoint or "config" not in checkpoint:
        raise InputError(f"{path}: field 'model'/'config': missing (not a `train cda` checkpoint)")
    return checkpoint


def checkpoint_config(checkpoint: dict[str, Any], source: str | Path = "checkpoint") -> TrainConfig:
    """The training config stored in a checkpoint."""
    return from_mapping(TrainConfig, checkpoint["config"], source=f"{source}: config")


def make_checkpoint(model: torch.nn.Module, optimizer: torch.optim.Optimizer | None, scheduler: Any,
                    scaler: Any, epoch: int, config: TrainConfig, metrics: dict, threshold: float,
                    dataset_hash: str | None, history: list | None = None,
                    commit: str | None = None) -> dict[str, Any]:
    """The checkpoint dict (plain types and tensors only); ``commit``: the code's commit when the run
    started (default: the current one)."""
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
        "history": history or [],
    }


def export_checkpoint(source: str | Path, destination: str | Path, half: bool = True) -> Path:
    """Keep what inference needs (model, config, metrics, threshold, provenance), half precision."""
    checkpoint = load_checkpoint(source)
    state = {k: (v.half() if half and torch.is_floating_point(v) else v) for k, v in checkpoint["model"].items()}
    slim = {k: v for k, v in checkpoint.items() if k not in ("optimizer", "scheduler", "scaler", "model")}
    slim["model"] = state
    return save_checkpoint(destination, slim)


def ellipse_bias(checkpoint: dict[str, Any]) -> np.ndarray:
    """The constant part of a checkpoint's ellipse calibration, ``[x, y, a, b]`` px (zeros when none).

    ``train calibrate`` measures it: the median error (fitted minus true) of the detector's
    true-positive ellipses on a calibration split. :func:`ellipse_offsets` adds the part that
    follows the Sun.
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


def apply_ellipse_bias(ellipses: np.ndarray, bias: np.ndarray) -> np.ndarray:
    """Ellipses (N, 5) ``[x, y, a, b, theta]`` with a calibration ``[x, y, a, b]`` subtracted.

    Axes stay positive and ordered: where the correction leaves ``b > a`` the two swap and the
    angle turns by pi/2.
    """
    out = np.array(ellipses, dtype=float, copy=True).reshape(-1, 5)
    if not np.any(bias):
        return out
    out[:, :4] -= np.asarray(bias, dtype=float)
    return canonical_ellipses(out, min_axis_px=1e-3)


def load_detector(path: str | Path, device: str | torch.device = "cpu") -> tuple[torch.nn.Module, dict[str, Any]]:
    """The detector of a checkpoint, in eval mode on ``device`` (float32), and the checkpoint."""
    checkpoint = load_checkpoint(path)
    config = checkpoint_config(checkpoint, path)
    model_config: ModelConfig = config.model
    model = build_model(model_config, load_imagenet=False)
    state = {k: (v.float() if torch.is_floating_point(v) else v) for k, v in checkpoint["model"].items()}
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise InputError(f"{path}: field 'model': the weights do not fit the network of its config "
                         f"({str(exc).splitlines()[0][:160]})") from None
    model.to(device).eval()
    return model, checkpoint


def model_card(checkpoint_path: str | Path, run_dir: str | Path | None = None, test_metrics: dict | None = None,
               hardware: str | None = None, notes: str = "") -> str:
    """The model card (markdown) of an exported checkpoint: data, training, metrics, threshold."""
    import json
    import os
    import platform

    from stella.io import sha256_file

    checkpoint = load_checkpoint(checkpoint_path)
    history = checkpoint.get("history", [])
    config = checkpoint["config"]
    val = (checkpoint.get("metrics") or {}).get("val", {})
    manifest = {}
    if run_dir is not None and (Path(run_dir) / "manifest.json").is_file():
        manifest = json.loads((Path(run_dir) / "manifest.json").read_text())
    if run_dir is not None and (Path(run_dir) / "history.json").is_file():  # the whole run, past the chosen epoch
        history = json.loads((Path(run_dir) / "history.json").read_text())
    train_s = sum(h.get("train_s", 0.0) for h in history)
    hardware = hardware or (f"{platform.machine()} CPU, {os.cpu_count()} cores, torch threads "
                            f"{config.get('threads')}")
    lines = [f"# Crater detector `{Path(checkpoint_path).name}`", "",
             "Mask R-CNN on a MobileNetV2-FPN (strides 4-32), trained with `train cda` (training/).", "",
             "| | |", "|---|---|",
             f"| file sha256 | `{sha256_file(checkpoint_path)}` |",
             f"| size | {Path(checkpoint_path).stat().st_size / 1e6:.1f} MB (half precision) |",
             f"| training config | `{config.get('name')}` (resolved config inside the checkpoint) |",
             f"| dataset | `{manifest.get('dataset', '?')}` |",
             f"| dataset manifest sha256 | `{checkpoint.get('dataset_manifest_sha256')}` |",
             f"| training images / samples per epoch | {(manifest.get('counts') or {}).get('train_images', '?')} / "
             f"{(manifest.get('counts') or {}).get('samples_per_epoch', '?')} "
             f"({(config.get('data') or {}).get('crop_px')} px crops) |",
             f"| epochs run / chosen epoch (best validation F1) | {len(history)} of {config.get('epochs')} / "
             f"{checkpoint['epoch'] + 1} |",
             f"| hardware | {hardware} |",
             f"| training wall time | {train_s / 60:.1f} min of training steps, "
             f"{sum(h.get('val_s_per_image', 0) * (val.get('images') or 0) for h in history) / 60:.1f} min of "
             "validation |",
             f"| confidence threshold | {checkpoint['threshold']:.2f} (best validation F1) |",
             f"| ellipse calibration | {_calibration_text(checkpoint)} |",
             f"| commit | `{checkpoint.get('commit')}` |", "",
             "## Validation per epoch", "", "| epoch | loss | precision | recall | F1 | threshold |",
             "|---|---|---|---|---|---|"]
    for h in history:
        v = h["val"]
        lines.append(f"| {h['epoch'] + 1} | {h['train'].get('loss', float('nan')):.3f} | {v['precision']:.3f} | "
                     f"{v['recall']:.3f} | {v['f1']:.3f} | {v['threshold']:.2f} |")
    if test_metrics:
        lines += ["", "## Test metrics", "", "| set | precision | recall | F1 | detections / image | "
                  "true positives / image |", "|---|---|---|---|---|---|"]
        for name, t in test_metrics.items():
            lines.append(f"| {name} | {t['precision']:.3f} | {t['recall']:.3f} | {t['f1']:.3f} | "
                         f"{t['detections_per_image']:.2f} | {t['true_positives_per_image']:.2f} |")
    if notes:
        lines += ["", notes]
    return "\n".join(lines) + "\n"


def _calibration_text(checkpoint: dict[str, Any]) -> str:
    bias = checkpoint.get("ellipse_bias")
    if not bias:
        return "none"
    values = ", ".join(f"{k[0]} {bias[k]:+.3f}" for k in ELLIPSE_BIAS_FIELDS)
    text = (f"{values} px subtracted (median error of {bias.get('true_positives')} true positives on "
            f"`{bias.get('dataset')}`, split {bias.get('split')}, at threshold {bias.get('threshold', float('nan')):.2f})")
    table = bias.get("by_solar_angle")
    if table:
        edges = table["edges_deg"]
        rows = "; ".join(f"{edges[k]:g}-{edges[k + 1]:g} deg: along {table['along_sun_px'][k]:+.2f}, across "
                         f"{table['across_sun_px'][k]:+.2f}, a {table['a_px'][k]:+.2f}, b {table['b_px'][k]:+.2f} "
                         f"({table['true_positives'][k]})" for k in range(len(edges) - 1))
        text += f"; and by solar angle, px (true positives): {rows}"
    return text
