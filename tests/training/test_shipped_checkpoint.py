"""The shipped detector (checkpoints/cda_cpu.pt) loads safely and its model card describes this file."""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

import torch

SHIPPED = Path(__file__).resolve().parents[2] / "checkpoints" / "cda_cpu.pt"


def test_the_shipped_checkpoint_loads_with_weights_only_and_runs():
    from training.checkpoint import load_detector
    from training.inference import predict

    model, checkpoint = load_detector(SHIPPED)
    assert checkpoint["config"]["name"] == "cda_cpu"
    assert SHIPPED.stat().st_size < 25e6
    assert all(v.dtype == torch.float16 for v in checkpoint["model"].values() if torch.is_floating_point(v))
    assert 0.05 <= checkpoint["threshold"] <= 0.95
    assert checkpoint["metrics"]["val"]["f1"] > 0.8  # what best.pt recorded when it was chosen
    image = torch.zeros(256, 256).numpy()
    prediction = predict(model, [image])[0]  # a black image: no crater above the threshold
    assert prediction.image_size == (256, 256)
    assert (prediction.scores >= checkpoint["threshold"]).sum() == 0


def test_the_model_card_names_the_file_it_sits_beside():
    card = SHIPPED.with_suffix(".md").read_text()
    digest = hashlib.sha256(SHIPPED.read_bytes()).hexdigest()
    assert re.search(r"file sha256 \| `([0-9a-f]{64})`", card).group(1) == digest
