"""The shipped detectors (checkpoints/cda_cpu_moon.pt, the main job's, and cda_cpu.pt, the legacy world's) load
safely, and each model card describes the file it sits beside."""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

import pytest
import torch

CHECKPOINTS = Path(__file__).resolve().parents[2] / "checkpoints"
SHIPPED = CHECKPOINTS / "cda_cpu.pt"
#: (file, training config name, validation F1 that best.pt recorded when it was chosen). The moon detector's
#: validation split is of the moon world with its highland relief since stage 4 (recorded: 0.477; stage 3 had
#: 0.539 on the world before the relief).
FILES = [(SHIPPED, "cda_cpu", 0.8), (CHECKPOINTS / "cda_cpu_moon.pt", "cda_cpu_moon", 0.45)]


@pytest.mark.parametrize("path, name, min_f1", FILES, ids=lambda v: getattr(v, "name", None))
def test_the_shipped_checkpoint_loads_with_weights_only_and_runs(path, name, min_f1):
    from training.checkpoint import load_detector
    from training.inference import predict

    model, checkpoint = load_detector(path)
    assert checkpoint["config"]["name"] == name
    assert path.stat().st_size < 25e6
    assert all(v.dtype == torch.float16 for v in checkpoint["model"].values() if torch.is_floating_point(v))
    assert 0.05 <= checkpoint["threshold"] <= 0.95
    assert checkpoint["metrics"]["val"]["f1"] > min_f1
    image = torch.zeros(256, 256).numpy()
    prediction = predict(model, [image])[0]  # a black image: no crater above the threshold
    assert prediction.image_size == (256, 256)
    assert (prediction.scores >= checkpoint["threshold"]).sum() == 0


@pytest.mark.parametrize("path", [f[0] for f in FILES], ids=lambda p: p.name)
def test_the_model_card_names_the_file_it_sits_beside(path):
    card = path.with_suffix(".md").read_text()
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    assert re.search(r"file sha256 \| `([0-9a-f]{64})`", card).group(1) == digest
