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

import torch

from stella.config import from_mapping, to_mapping
from stella.errors import InputError
from stella.io import atomic_write_bytes, git_commit
from training.config import ModelConfig, TrainConfig
from training.model import build_model

CHECKPOINT_FORMAT = "stella-cda-1"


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
                    dataset_hash: str | None, history: list | None = None) -> dict[str, Any]:
    """The checkpoint dict (plain types and tensors only)."""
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
        "commit": git_commit(),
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
