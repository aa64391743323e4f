"""``train cda`` (training.train.train_cda): resume equals an uninterrupted run; two gloo processes finish."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import training.train as train_module
from stella.errors import InputError
from training.checkpoint import load_checkpoint
from training.config import load_train_config

SMOKE_CONFIG = Path(__file__).resolve().parents[2] / "configs" / "train_cda_smoke.yaml"


class Interrupted(Exception):
    """Stands for a run killed right after an epoch's last.pt was written."""


def test_one_epoch_plus_resume_equals_two_epochs_straight(smoke_dataset, tmp_path, monkeypatch):
    config = load_train_config(SMOKE_CONFIG, ["epochs=2"])
    straight = train_module.train_cda(smoke_dataset, tmp_path / "straight", config, progress=False)
    assert straight.epochs_run == 2

    real_save = train_module.save_checkpoint

    def save_then_die_after_epoch_0(path, checkpoint):
        written = real_save(path, checkpoint)
        if Path(path).name == "last.pt" and checkpoint["epoch"] == 0:
            raise Interrupted
        return written

    monkeypatch.setattr(train_module, "save_checkpoint", save_then_die_after_epoch_0)
    with pytest.raises(Interrupted):
        train_module.train_cda(smoke_dataset, tmp_path / "resumed", config, progress=False)
    monkeypatch.undo()
    after_epoch_0 = load_checkpoint(tmp_path / "resumed" / "last.pt")
    assert after_epoch_0["epoch"] == 0
    resumed = train_module.train_cda(smoke_dataset, tmp_path / "resumed", config, resume=True, progress=False)
    assert resumed.epochs_run == 1

    a = load_checkpoint(tmp_path / "straight" / "last.pt")
    b = load_checkpoint(tmp_path / "resumed" / "last.pt")
    assert a["epoch"] == b["epoch"] == 1
    assert a["model"].keys() == b["model"].keys()
    # Exact equality holds on the CPU (same seeds, one thread): not merely allclose.
    differing = [k for k in a["model"] if not torch.equal(a["model"][k], b["model"][k])]
    assert differing == []
    moved = [k for k in b["model"] if not torch.equal(b["model"][k], after_epoch_0["model"][k])]
    assert len(moved) > 10  # the resumed epoch did train
    assert a["scheduler"]["last_epoch"] == b["scheduler"]["last_epoch"]
    momentum_a = [s["momentum_buffer"] for s in a["optimizer"]["state"].values()]
    momentum_b = [s["momentum_buffer"] for s in b["optimizer"]["state"].values()]
    assert all(torch.equal(x, y) for x, y in zip(momentum_a, momentum_b, strict=True))
    history_a = json.loads((tmp_path / "straight" / "history.json").read_text())
    history_b = json.loads((tmp_path / "resumed" / "history.json").read_text())
    assert [h["train"] for h in history_a] == [h["train"] for h in history_b]
    assert [h["val"] for h in history_a] == [h["val"] for h in history_b]


def test_resume_with_another_config_or_a_finished_folder_without_resume_is_refused(smoke_run):
    config = load_train_config(SMOKE_CONFIG)
    with pytest.raises(InputError, match="already holds a training run"):
        train_module.train_cda(_dataset_of(smoke_run), smoke_run, config, progress=False)
    other = load_train_config(SMOKE_CONFIG, ["optim.lr=0.001"])
    with pytest.raises(InputError, match="started with another config"):
        train_module.train_cda(_dataset_of(smoke_run), smoke_run, other, resume=True, progress=False)


def _dataset_of(run: Path) -> str:
    return json.loads((run / "manifest.json").read_text())["dataset"]


def test_two_process_gloo_torchrun_on_the_smoke_dataset_finishes(smoke_dataset, tmp_path):
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
               "-m", "training.cli", "cda", "--dataset", str(smoke_dataset), "--config", str(SMOKE_CONFIG),
               "--out", str(out), "--no-progress"]
    result = subprocess.run(command, env=env, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    assert (out / "best.pt").is_file() and (out / "last.pt").is_file()
    history = json.loads((out / "history.json").read_text())
    assert len(history) == 1 and history[0]["epoch"] == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["world_size"] == 2
    # 7 training images over 2 ranks: 3 samples each, batches of 2 -> 2 steps per rank
    assert manifest["counts"]["samples_per_epoch"] == 7


def test_init_checkpoint_starts_a_run_from_that_checkpoints_weights_and_refuses_another_network(smoke_run, tmp_path):
    from stella.errors import InputError
    from training.checkpoint import load_checkpoint
    from training.config import load_train_config
    from training.model import build_model
    from training.train import init_weights

    best = smoke_run / "best.pt"
    config = load_train_config(SMOKE_CONFIG, [f"init_checkpoint={best}"])
    assert config.init_checkpoint == str(best)
    model = build_model(config.model, image_size_px=128)
    weights = load_checkpoint(best)["model"]
    name = "roi_heads.box_predictor.cls_score.weight"
    assert not torch.equal(model.state_dict()[name], weights[name].float())
    init_weights(model, best)
    torch.testing.assert_close(model.state_dict()[name], weights[name].float())
    other = build_model(load_train_config(SMOKE_CONFIG, ["model.fpn_channels=32"]).model, image_size_px=128)
    with pytest.raises(InputError, match=r"best.pt: field 'model\..*do not fit the network"):
        init_weights(other, best)


def test_the_moon_world_training_configs_load_with_their_augmentation_and_label_filter():
    from training.config import load_train_config

    configs = Path(__file__).resolve().parents[2] / "configs"
    stage1 = load_train_config(configs / "train_cda_cpu_moon.yaml")
    assert stage1.augment.dihedral_p == 1.0 and stage1.augment.scale_range == (0.5, 2.0)
    assert stage1.data.min_label_contrast == 1.3 and stage1.data.label_contrast_below_px is None
    stage2 = load_train_config(configs / "train_cda_cpu_moon_stage2.yaml")
    assert stage2.init_checkpoint.endswith("stage1_best_epoch5.pt") and stage2.data.label_contrast_below_px == 24.0
    assert stage2.model == dataclasses.replace(stage1.model, rpn_pre_nms_top_n_train=3000,
                                               rpn_post_nms_top_n_train=2000, box_batch_size_per_image=512,
                                               rpn_level_reserve=300, rpn_level_batch=32, roi_canonical_px=56,
                                               roi_large_px=40.0)
    assert stage2.data.large_crater_crop_p == 0.4 and stage1.data.large_crater_crop_p == 0.0
    # Stage 3 trains stage 2's network on with everything else the same but the learning rate.
    stage3 = load_train_config(configs / "train_cda_cpu_moon_stage3.yaml")
    assert stage3.init_checkpoint == "runs/cda_moon2/best.pt" and stage3.optim.lr == 0.002
    assert dataclasses.replace(stage3, init_checkpoint=stage2.init_checkpoint,
                               optim=dataclasses.replace(stage3.optim, lr=stage2.optim.lr)) == stage2
