"""Checkpoints are read with ``torch.load(weights_only=True)``: a file carrying a pickled object is refused."""

from __future__ import annotations

import collections
import os

import cv2
import numpy as np
import pytest
import torch

from stella.errors import InputError
from training.checkpoint import load_checkpoint, save_checkpoint


class CustomObject:
    """Any class of ours: unpickling it would run arbitrary code paths."""

    def __init__(self) -> None:
        self.value = 1


class SubclassedDict(collections.OrderedDict):
    pass


class MakesADirectory:
    """Unpickling this object calls os.mkdir(path): the classic pickle payload."""

    def __init__(self, path: str) -> None:
        self.path = path

    def __reduce__(self):
        return os.mkdir, (self.path,)


def plain_checkpoint() -> dict:
    return {"model": {"w": torch.ones(2)}, "config": {"name": "cda"}, "epoch": 0, "threshold": 0.5}


@pytest.mark.parametrize("payload", [CustomObject(), SubclassedDict(a=torch.zeros(1))], ids=["class", "dict-subclass"])
def test_a_checkpoint_carrying_a_pickled_object_is_refused(tmp_path, payload):
    path = tmp_path / "bad.pt"
    torch.save({**plain_checkpoint(), "extra": payload}, path)
    with pytest.raises(InputError, match="refused: the checkpoint holds objects other than tensors"):
        load_checkpoint(path)


def test_a_pickle_payload_is_never_run(tmp_path):
    marker = tmp_path / "payload-ran"
    path = tmp_path / "bad.pt"
    torch.save({**plain_checkpoint(), "extra": MakesADirectory(str(marker))}, path)
    with pytest.raises(InputError, match="refused"):
        load_checkpoint(path)
    assert not marker.exists()


def test_a_plain_checkpoint_round_trips(tmp_path):
    saved = {**plain_checkpoint(), "history": [{"epoch": 0, "val": {"f1": 0.5}}], "metrics": None}
    loaded = load_checkpoint(save_checkpoint(tmp_path / "ok.pt", saved))
    assert torch.equal(loaded["model"]["w"], torch.ones(2))
    assert loaded["history"] == saved["history"] and loaded["threshold"] == 0.5


def test_stella_detect_with_a_pickled_checkpoint_exits_2_with_one_error_line(tmp_path, run_cli):
    from stella.cli import app

    images = tmp_path / "images"
    images.mkdir()
    cv2.imwrite(str(images / "frame.png"), np.full((32, 32), 128, np.uint8))
    path = tmp_path / "bad.pt"
    torch.save({**plain_checkpoint(), "extra": CustomObject()}, path)
    code, out, err = run_cli(app, ["detect", "--checkpoint", path, "--images", images, "--out",
                                   tmp_path / "det.parquet", "--no-progress"])
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "bad.pt: refused" in lines[0]
    assert not (tmp_path / "det.parquet").exists()
