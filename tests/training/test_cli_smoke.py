"""CLI smoke: ``train cda`` -> ``train evaluate`` / ``train export`` -> ``stella detect`` -> ``stella locate``.

One smoke-trained checkpoint (the session's ``smoke_run``) feeds every test. The smoke model
is barely trained: its scores all lie near 0.5, so detection runs pass ``--threshold 0.05``.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from stella.io.dataset import Dataset
from training.checkpoint import load_checkpoint, load_detector

SMOKE_CONFIG = Path(__file__).resolve().parents[2] / "configs" / "train_cda_smoke.yaml"
DETECTION_COLUMNS = ["image_id", "x_px", "y_px", "a_px", "b_px", "theta_rad", "score"]


def stella_app():
    from stella.cli import app

    return app


def train_app():
    from training.cli import app

    return app


def test_train_cda_writes_best_last_history_manifest_and_tensorboard(smoke_run):
    history = json.loads((smoke_run / "history.json").read_text())
    assert [h["epoch"] for h in history] == [0]
    best = load_checkpoint(smoke_run / "best.pt")
    assert best["epoch"] == 0 and best["threshold"] == history[0]["val"]["threshold"]
    assert best["metrics"]["val"] == history[0]["val"] and best["metrics"]["val"]["images"] == 2  # max_val_images
    assert best["dataset_manifest_sha256"] and best["config"]["name"] == "cda_smoke"
    assert set(best) >= {"model", "optimizer", "scheduler", "scaler", "epoch", "config", "metrics", "threshold",
                         "commit", "dataset_manifest_sha256"}
    assert any(p.name.startswith("events.out.tfevents") for p in (smoke_run / "tb").iterdir())


def test_train_evaluate_reports_table3_on_the_test_split(smoke_run, smoke_dataset, tmp_path, run_cli, monkeypatch):
    from training import evaluation

    monkeypatch.setattr(evaluation, "VISIBILITY_CONTRASTS", (0.0, 2.0))  # a floor below every label first
    out = tmp_path / "cda_metrics.json"
    code, stdout, err = run_cli(train_app(), ["evaluate", "--checkpoint", smoke_run / "best.pt", "--dataset",
                                              smoke_dataset, "--split", "test", "--out", out, "--no-progress"])
    assert code == 0, err
    assert "paper CRESENT+" in stdout
    report = json.loads(out.read_text())
    test_ids = set(Dataset(smoke_dataset).split_ids("test").tolist())
    coco = json.loads((smoke_dataset / "annotations.json").read_text())
    n_gt = sum(int(a["image_id"]) in test_ids for a in coco["annotations"])
    assert report["images"] == len(test_ids) == 3
    assert report["table3"]["ground_truth_per_image"] == pytest.approx(n_gt / 3)
    assert sum(row["ground_truth"] for row in report["recall_by_size"]) == n_gt
    # Every label in one contrast cell (the smoke set's masks were made from its renders) or counted apart.
    with_contrast = sum(a.get("contrast") is not None for a in coco["annotations"] if int(a["image_id"]) in test_ids)
    by_contrast = report["recall_by_contrast"]
    assert sum(map(sum, by_contrast["ground_truth"])) == sum(by_contrast["ground_truth_by_contrast"]) == with_contrast > 0
    assert by_contrast["labels_unbinned"] == n_gt - with_contrast
    assert "recall by label contrast: " in stdout
    # The smoke checkpoint keeps every label (no training filter), so the floor 0 scores them all and
    # nothing is ignored: the visibility table's first row is Table 3 itself.
    first = report["f1_by_visibility"][0]
    assert first["labels"] == n_gt and first["ignored_detections"] == 0
    assert (first["precision"], first["recall"], first["f1"]) == pytest.approx(
        (report["table3"]["precision"], report["table3"]["recall"], report["table3"]["f1"]))
    assert "fainter ones ignored" in stdout
    k = report["sweep"]["threshold"].index(report["threshold"])
    assert report["table3"]["detections_per_image"] == pytest.approx(report["sweep"]["detections"][k] / 3)
    assert report["table3"]["f1"] == pytest.approx(max(report["sweep"]["f1"]))
    assert out.with_suffix(".pr.png").is_file()


def test_train_export_is_smaller_half_precision_and_loads(smoke_run, tmp_path, run_cli):
    out = tmp_path / "cda_smoke.pt"
    code, stdout, err = run_cli(train_app(), ["export", "--checkpoint", smoke_run / "best.pt", "--out", out])
    assert code == 0, err
    assert out.stat().st_size < 0.6 * (smoke_run / "best.pt").stat().st_size
    full, slim = load_checkpoint(smoke_run / "best.pt"), load_checkpoint(out)
    assert "optimizer" not in slim and slim["threshold"] == full["threshold"]
    for name, value in slim["model"].items():
        if torch.is_floating_point(full["model"][name]):
            assert value.dtype == torch.float16, name
            assert torch.equal(value, full["model"][name].half()), name
        else:
            assert torch.equal(value, full["model"][name]), name
    model, _ = load_detector(out)
    assert next(model.parameters()).dtype == torch.float32 and not model.training


@pytest.fixture(scope="module")
def detections(smoke_run, smoke_dataset, tmp_path_factory):
    """``stella detect --dataset --split test`` (threshold 0.05) and ``--images`` on a folder of
    non-numeric names holding test images 4 (``alpha.png``) and 1 (``zeta.png``)."""
    from stella.cli_support import run_app

    root = tmp_path_factory.mktemp("detect")
    folder = root / "renamed"
    folder.mkdir()
    shutil.copy(smoke_dataset / "images" / "000004.png", folder / "alpha.png")
    shutil.copy(smoke_dataset / "images" / "000001.png", folder / "zeta.png")
    runs = {"dataset": ["--dataset", smoke_dataset, "--split", "test"], "images": ["--images", folder]}
    for name, source in runs.items():
        with pytest.raises(SystemExit) as exit_info:
            run_app(stella_app(), [str(a) for a in ["detect", "--checkpoint", smoke_run / "best.pt", *source,
                                                    "--threshold", "0.05", "--out", root / f"{name}.parquet",
                                                    "--no-progress"]])
        assert exit_info.value.code in (0, None)
    return root, folder


def test_stella_detect_on_a_dataset_writes_the_detections_schema(detections, smoke_dataset):
    root, _ = detections
    table = pq.read_table(root / "dataset.parquet")
    assert table.column_names == DETECTION_COLUMNS
    assert str(table.schema.field("image_id").type) == "int64"
    columns = {name: table.column(name).to_numpy() for name in DETECTION_COLUMNS}
    assert table.num_rows > 50
    assert set(columns["image_id"].tolist()) <= {1, 4, 7}
    assert np.all(columns["a_px"] >= columns["b_px"]) and np.all(columns["b_px"] >= 1.0)
    assert np.all((columns["theta_rad"] >= 0) & (columns["theta_rad"] < np.pi))
    assert np.all((columns["score"] >= 0.05) & (columns["score"] <= 1.0))
    # Each mask lies in the image, so its ellipse's centre is within a semi-major axis of it (a
    # crater cut by the image edge can have its centre outside).
    a = columns["a_px"]
    assert np.all((columns["x_px"] > -1 - a) & (columns["x_px"] < 256 + a) & (columns["y_px"] > -1 - a)
                  & (columns["y_px"] < 256 + a))
    manifest = json.loads((root / "dataset.manifest.json").read_text())
    assert manifest["config"]["threshold"] == 0.05 and manifest["counts"]["detections"] == table.num_rows
    assert manifest["images"] == {str(i): str(smoke_dataset / "images" / f"{i:06d}.png") for i in (1, 4, 7)}


def test_stella_detect_on_non_numeric_names_uses_sorted_positions_recorded_in_the_manifest(detections):
    root, folder = detections
    manifest = json.loads((root / "images.manifest.json").read_text())
    assert manifest["images"] == {"0": str(folder / "alpha.png"), "1": str(folder / "zeta.png")}
    by_images = pq.read_table(root / "images.parquet").to_pydict()
    by_dataset = pq.read_table(root / "dataset.parquet").to_pydict()

    def rows(table, image_id):
        keep = [k for k, i in enumerate(table["image_id"]) if i == image_id]
        return np.array([[table[c][k] for c in DETECTION_COLUMNS[1:]] for k in keep])

    # alpha.png is dataset image 4, zeta.png dataset image 1: same pixels, same detections
    np.testing.assert_allclose(rows(by_images, 0), rows(by_dataset, 4))
    np.testing.assert_allclose(rows(by_images, 1), rows(by_dataset, 1))
    assert len(rows(by_images, 0)) > 0


def test_stella_detect_defaults_to_the_checkpoint_threshold(smoke_run, detections, tmp_path, run_cli):
    _, folder = detections
    code, stdout, err = run_cli(stella_app(), ["detect", "--checkpoint", smoke_run / "best.pt", "--images", folder,
                                               "--out", tmp_path / "d.parquet", "--no-progress"])
    assert code == 0, err
    threshold = load_checkpoint(smoke_run / "best.pt")["threshold"]
    assert json.loads((tmp_path / "d.manifest.json").read_text())["config"]["threshold"] == threshold
    scores = pq.read_table(tmp_path / "d.parquet").column("score").to_numpy()
    assert np.all(scores >= threshold)


def test_stella_locate_reads_the_detections_unchanged(detections, smoke_dataset, tmp_path, run_cli):
    root, _ = detections
    priors, estimates = tmp_path / "priors.parquet", tmp_path / "estimates.parquet"
    code, _, err = run_cli(stella_app(), ["make-priors", "--dataset", smoke_dataset, "--out", priors])
    assert code == 0, err
    code, stdout, err = run_cli(stella_app(), ["locate", "--detections", root / "dataset.parquet", "--priors", priors,
                                               "--catalogue", smoke_dataset / "catalogue.parquet", "--camera",
                                               smoke_dataset / "camera.json", "--out", estimates])
    assert code == 0, err
    table = pq.read_table(estimates).to_pydict()
    status = {i: s for i, m, s in zip(table["image_id"], table["method"], table["status"]) if m == "core"}
    assert sorted(status) == list(range(12))  # one row per prior
    assert {i for i, s in status.items() if s != "no-detections"} == {1, 4, 7}  # the detected test images


def test_stella_detect_with_a_missing_checkpoint_gives_one_error_line(smoke_dataset, tmp_path, run_cli):
    code, _, err = run_cli(stella_app(), ["detect", "--checkpoint", tmp_path / "none.pt", "--dataset", smoke_dataset,
                                          "--out", tmp_path / "d.parquet", "--no-progress"])
    assert code == 2
    assert err.strip().splitlines() == [f"error: {tmp_path / 'none.pt'}: checkpoint not found"]


def test_a_dataset_without_images_gives_one_error_line_to_detect_train_and_evaluate(smoke_run, smoke_dataset,
                                                                                    tmp_path, run_cli):
    bare = tmp_path / "bare"
    shutil.copytree(smoke_dataset, bare, ignore=shutil.ignore_patterns("images"))
    code, _, err = run_cli(stella_app(), ["detect", "--checkpoint", smoke_run / "best.pt", "--dataset", bare,
                                          "--out", tmp_path / "d.parquet", "--no-progress"])
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {bare / 'images' / '000000.png'}: image not found")
    code, _, err = run_cli(train_app(), ["cda", "--dataset", bare, "--config", SMOKE_CONFIG, "--out",
                                         tmp_path / "run", "--no-progress"])
    assert code == 2
    assert err.strip().splitlines() == [f"error: {bare / 'images'}: folder not found (render the dataset first: "
                                        "datagen render)"]
    assert not (tmp_path / "run" / "last.pt").exists()
    code, _, err = run_cli(train_app(), ["evaluate", "--checkpoint", smoke_run / "best.pt", "--dataset", bare,
                                         "--out", tmp_path / "m.json", "--no-progress"])
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {bare / 'images' / '000001.png'}: image not found")


def test_stella_detect_on_an_empty_image_folder_gives_one_error_line(smoke_run, tmp_path, run_cli):
    (tmp_path / "empty").mkdir()
    code, _, err = run_cli(stella_app(), ["detect", "--checkpoint", smoke_run / "best.pt", "--images",
                                          tmp_path / "empty", "--out", tmp_path / "d.parquet", "--no-progress"])
    assert code == 2
    assert err.strip().splitlines() == [f"error: {tmp_path / 'empty'}: no PNG or TIFF images"]


def test_table3_with_a_label_filter_matches_only_the_kept_labels(smoke_run, smoke_dataset, tmp_path, monkeypatch):
    """A checkpoint trained with a contrast filter is scored on the labels it keeps: Table 3's matches are those
    of the kept labels' columns alone, the same true positives the visibility table finds at that floor."""
    from training import evaluation
    from training.checkpoint import save_checkpoint

    coco = json.loads((smoke_dataset / "annotations.json").read_text())
    contrasts = np.sort([a["contrast"] for a in coco["annotations"]])
    gaps = np.diff(contrasts)
    middle = slice(len(gaps) // 4, 3 * len(gaps) // 4)  # the floor in the widest gap of the middle half
    k = len(gaps) // 4 + int(np.argmax(gaps[middle]))
    floor = float((contrasts[k] + contrasts[k + 1]) / 2)
    ckpt = load_checkpoint(smoke_run / "best.pt")
    config = {**ckpt["config"], "data": {**ckpt["config"]["data"], "min_label_contrast": floor,
                                         "label_contrast_below_px": None}}
    filtered = tmp_path / "filtered.pt"
    save_checkpoint(filtered, {**ckpt, "config": config})
    monkeypatch.setattr(evaluation, "VISIBILITY_CONTRASTS", (floor,))
    report = evaluation.evaluate_checkpoint(filtered, smoke_dataset, split="all", threshold=0.05, progress=False)
    row = report["f1_by_visibility"][0]
    images = report["images"]
    kept = round(report["table3"]["ground_truth_per_image"] * images)
    assert 0 < kept < len(contrasts) and row["labels"] == kept
    assert row["true_positives"] == round(report["table3"]["true_positives_per_image"] * images) > 0
