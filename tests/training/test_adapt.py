"""``train adapt``: self-training on unlabelled images (training.adapt), on the smoke dataset and checkpoint."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from stella.io.dataset import Dataset
from training.adapt import AdaptConfig, mask_annotations, pseudo_threshold
from training.checkpoint import load_checkpoint, validate_checkpoint
from training.cli import app
from training.data import decode_rle


@pytest.fixture(scope="module")
def mission_images(smoke_dataset, tmp_path_factory):
    """The smoke test split's images under other names, as a mission's unlabelled folder (no annotations)."""
    folder = tmp_path_factory.mktemp("mission") / "images"
    folder.mkdir()
    dataset = Dataset(smoke_dataset)
    for k, image_id in enumerate(dataset.split_ids("test")):
        shutil.copyfile(dataset.image_path(int(image_id)), folder / f"frame_{k}.png")
    return folder


@pytest.fixture(scope="module")
def adapted(smoke_run, smoke_dataset, mission_images, tmp_path_factory):
    from stella.cli_support import run_app

    out = tmp_path_factory.mktemp("adapted") / "adapted.pt"
    argv = ["adapt", "--checkpoint", str(smoke_run / "best.pt"), "--images", str(mission_images),
            "--dataset", str(smoke_dataset), "--out", str(out), "--no-progress",
            "--set", "pseudo_threshold=0.05", "--set", "epochs=1", "--set", "samples_per_image=1",
            "--set", "min_semi_minor_px=1.0"]
    with pytest.raises(SystemExit) as exit_info:
        run_app(app, argv)
    assert exit_info.value.code in (0, None)
    return out, argv


def test_adapt_writes_a_checkpoint_fine_tuned_from_the_source_with_its_pseudo_labels_recorded(adapted, smoke_run,
                                                                                              mission_images):
    out, _ = adapted
    checkpoint = load_checkpoint(out)
    config = validate_checkpoint(checkpoint, out)
    assert config.name.endswith("_adapted") and config.init_checkpoint == str((smoke_run / "best.pt").resolve())
    assert config.epochs == 1 and config.optim.lr == AdaptConfig().lr
    work = out.with_name(out.name + ".adapt")
    labels = json.loads((work / "pseudo_labels.json").read_text())
    files = sorted(p.name for p in mission_images.iterdir())
    assert [item["file"].rsplit("/", 1)[-1] for item in labels["images"]] == files
    scores = np.concatenate([item["scores"] for item in labels["images"]])
    assert scores.size > 0 and scores.min() >= 0.05
    manifest = json.loads((work / "data" / "manifest.json").read_text())
    assert manifest["stage"] == "train adapt" and manifest["counts"]["mission_images"] == len(files)
    assert manifest["counts"]["pseudo_labels"] == scores.size


def test_the_adapt_dataset_mixes_render_and_mission_images_and_validates_on_the_renders_only(adapted,
                                                                                            smoke_dataset):
    out, _ = adapted
    data = Dataset(out.with_name(out.name + ".adapt") / "data")
    renders = Dataset(smoke_dataset)
    split = json.loads(data.path("split.json").read_text())
    sources = {int(im["id"]): im.get("source") for im in data.annotations["images"]}
    mission = {i for i, s in sources.items() if s is not None}
    assert len(split["val"]) == renders.split_ids("val").size and not mission & set(split["val"])
    train = split["train"]
    n_render = renders.split_ids("train").size
    # equal shares by default: the mission's images repeated to about as many samples as the renders
    assert sum(i in mission for i in train) >= n_render - len(mission) and set(train) >= mission
    # the render annotations keep their masks, re-keyed to the new ids
    assert sum(1 for a in data.annotations["annotations"] if int(a["image_id"]) not in mission) == sum(
        1 for a in renders.annotations["annotations"]
        if int(a["image_id"]) in set(map(int, renders.split_ids("train"))) | set(map(int, renders.split_ids("val"))))


def test_a_second_run_resumes_and_trains_nothing_again(adapted, run_cli):
    out, argv = adapted
    last = out.with_name(out.name + ".adapt") / "run" / "last.pt"
    before = last.stat().st_mtime_ns
    code, stdout, stderr = run_cli(app, argv)
    assert code == 0, stderr
    assert last.stat().st_mtime_ns == before and "adapted on" in stdout
    assert "recalibrate" not in stdout  # the smoke checkpoint holds no calibration to lose


def test_adapting_a_calibrated_checkpoint_says_to_recalibrate_the_result():
    from training.adapt import calibration_note

    note = calibration_note({"ellipse_bias": {"x_px": 0.45, "y_px": 0.50}}, "src.pt", "out/adapted.pt")
    assert note.startswith("note: src.pt held an ellipse calibration")
    assert "train calibrate --checkpoint out/adapted.pt" in note and note.endswith("--out out/adapted.pt")
    assert calibration_note({"ellipse_bias": None}, "src.pt", "a.pt") is None
    assert calibration_note({}, "src.pt", "a.pt") is None


def test_pseudo_label_masks_cover_their_ellipses_and_the_default_threshold_is_above_the_checkpoints():
    ellipse = [20.0, 14.0, 6.0, 3.5, 0.4]
    (ann,) = mask_annotations([ellipse, [-50.0, -50.0, 3.0, 3.0, 0.0]], 40, 30, image_id=7, first_id=5)
    mask = decode_rle(ann["segmentation"])
    assert mask.shape == (30, 40) and ann["image_id"] == 7 and ann["id"] == 5
    assert abs(mask.sum() - np.pi * 6.0 * 3.5) < 8  # the ellipse's area, to the pixel edge
    assert mask[14, 20] == 1 and mask[0, 0] == 0
    assert pseudo_threshold(AdaptConfig(), 0.6) == pytest.approx(0.7)
    assert pseudo_threshold(AdaptConfig(), 0.9) == pytest.approx(0.95)
    assert pseudo_threshold(AdaptConfig(pseudo_threshold=0.5), 0.9) == 0.5


def test_a_folder_without_images_is_one_line_naming_the_flag(smoke_run, smoke_dataset, tmp_path, run_cli):
    empty = tmp_path / "empty"
    empty.mkdir()
    code, _, stderr = run_cli(app, ["adapt", "--checkpoint", smoke_run / "best.pt", "--images", empty,
                                    "--dataset", smoke_dataset, "--out", tmp_path / "x.pt"])
    assert code != 0 and "--images" in stderr and "no image" in stderr and "Traceback" not in stderr
    assert len(stderr.strip().splitlines()) == 1


def test_a_mask_is_checked_against_its_own_images_size_and_else_the_cameras(tmp_path):
    from pycocotools import mask as mask_utils

    from stella.errors import InputError

    def rle(h, w):
        return {"size": [h, w], "counts": mask_utils.encode(np.asfortranarray(np.ones((h, w), np.uint8)))["counts"]
                .decode()}

    (tmp_path / "camera.json").write_text(json.dumps({"fx_px": 50.0, "fy_px": 50.0, "cx_px": 31.5, "cy_px": 31.5,
                                                      "width_px": 64, "height_px": 64}))
    coco = {"images": [{"id": 1, "width": 40, "height": 30}, {"id": 2}],
            "annotations": [{"id": 1, "image_id": 1, "segmentation": rle(30, 40)},
                            {"id": 2, "image_id": 2, "segmentation": rle(64, 64)}]}
    (tmp_path / "annotations.json").write_text(json.dumps(coco))
    assert len(Dataset(tmp_path).annotations["annotations"]) == 2
    coco["annotations"][1]["segmentation"] = rle(30, 40)  # image 2 has no size: the camera's 64 x 64
    (tmp_path / "annotations.json").write_text(json.dumps(coco))
    with pytest.raises(InputError, match=r"annotation id 2 .*segmentation size 30x40 \(h x w\) is not its image's 64x64"):
        _ = Dataset(tmp_path).annotations
