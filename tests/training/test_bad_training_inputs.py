"""Issue 23: ``train cda | evaluate | calibrate | export`` on each bad input a tester found: exit 2,
one ``error:`` line naming the file or flag, and nothing written (no output, no folder, no
temporary file; the inputs untouched).

Each row is (name, argv built from a fresh :class:`World`, a fragment of the error line). The
world holds a copy of the smoke dataset and of the smoke-trained checkpoint (session fixtures of
``conftest.py``); a row may corrupt its copies before the command runs. No row trains: every
refusal comes before the first epoch.
"""

from __future__ import annotations

import errno
import functools
import json
import os
import shutil
import struct
import subprocess
import zlib
from pathlib import Path

import numpy as np
import pytest
import tifffile

from stella.errors import InputError
from stella.io.dataset import Dataset
from stella.io.png import SIGNATURE

SMOKE_CONFIG = Path(__file__).resolve().parents[2] / "configs" / "train_cda_smoke.yaml"


class World:
    """Copies of the smoke inputs in a test's folder, made on first use."""

    def __init__(self, root: Path, smoke_dataset: Path, smoke_run: Path) -> None:
        self.root, self.smoke_dataset, self.smoke_run = root, smoke_dataset, smoke_run
        self.out = root / "out"
        self.out.mkdir()

    @functools.cached_property
    def data(self) -> Path:
        shutil.copytree(self.smoke_dataset, self.root / "d")
        return self.root / "d"

    @functools.cached_property
    def ckpt(self) -> Path:
        """The smoke best.pt beside its run's history.json and manifest.json."""
        run = self.root / "in"
        run.mkdir()
        for name in ("best.pt", "history.json", "manifest.json"):
            shutil.copy(self.smoke_run / name, run / name)
        return run / "best.pt"

    def file(self, name: str, content: str | bytes) -> Path:
        path = self.root / "in-files" / name
        path.parent.mkdir(exist_ok=True)
        path.write_bytes(content.encode() if isinstance(content, str) else content)
        return path

    def first_train_image(self) -> Path:
        dataset = Dataset(self.data)
        return dataset.image_path(int(dataset.split_ids("train")[0]))

    def edit_json(self, name: str, change) -> None:
        path = self.data / name
        data = json.loads(path.read_text())
        change(data)
        path.write_text(json.dumps(data))


# ----------------------------------------------------------------------------- argv builders
def evaluate(w: World, *extra, out=None):
    return ["evaluate", "--checkpoint", w.ckpt, "--dataset", w.data, "--split", "test",
            "--out", out or w.out / "m.json", "--no-progress", *extra]


def calibrate(w: World, *extra, datasets=None, out=None):
    sources = [arg for d in (datasets or [w.data]) for arg in ("--dataset", d)]
    return ["calibrate", "--checkpoint", w.ckpt, *sources, "--split", "all", "--out", out or w.out / "c.pt",
            "--no-progress", *extra]


def export(w: World, *extra, out=None):
    return ["export", "--checkpoint", w.ckpt, "--out", out or w.out / "e.pt", *extra]


def cda(w: World, *extra, out=None, config=SMOKE_CONFIG):
    return ["cda", "--dataset", w.data, "--config", config, "--out", out or w.out / "run", "--no-progress", *extra]


def png_claiming(width: int, height: int) -> bytes:
    """A structurally whole PNG (every CRC right) whose header claims ``width`` x ``height`` px."""
    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)
    header = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return SIGNATURE + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(b"\x00" * 64)) + chunk(b"IEND", b"")


def small_png(w: World) -> list:
    import cv2

    cv2.imwrite(str(w.first_train_image()), np.zeros((128, 128), np.uint8))
    return cda(w)


def truncated_png(w: World) -> list:
    path = w.first_train_image()
    path.write_bytes(path.read_bytes()[:200])
    return cda(w)


def flipped_byte_png(w: World) -> list:
    path = w.first_train_image()
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    return cda(w)


def huge_png(w: World) -> list:
    w.first_train_image().write_bytes(png_claiming(20000, 20000))
    return cda(w)


def empty_val_split(w: World) -> list:
    w.edit_json("split.json", lambda split: split.__setitem__("val", []))
    return cda(w)


def other_dataset_resume(w: World) -> list:
    run = w.root / "run"
    shutil.copytree(w.smoke_run, run)
    w.edit_json("annotations.json", lambda coco: coco["annotations"].pop())  # one crater fewer
    return cda(w, "--resume", out=run)


def config_file(text: str):
    def build(w: World) -> list:
        return cda(w, config=w.file("cfg.yaml", text))
    return build


def metrics_file(content: str):
    def build(w: World) -> list:
        return export(w, "--test-metrics", w.file("cda_metrics.json", content))
    return build


def table3(**changes) -> str:
    base = {"precision": 0.8, "recall": 0.6, "f1": 0.69, "detections_per_image": 60.0, "true_positives_per_image": 48.0}
    return json.dumps({"table3": {**base, **changes}})


CASES = [
    # train evaluate: flags
    ("evaluate-threshold-negative", lambda w: evaluate(w, "--threshold", "-1"),
     "--threshold, value -1.0: must be a confidence in [0, 1]"),
    ("evaluate-threshold-2", lambda w: evaluate(w, "--threshold", "2"), "--threshold, value 2.0: must be a confidence"),
    ("evaluate-threshold-nan", lambda w: evaluate(w, "--threshold", "nan"), "--threshold, value nan: must be a confidence"),
    ("evaluate-limit-negative", lambda w: evaluate(w, "--limit", "-1"), "--limit, value -1: must be >= 1"),
    ("evaluate-limit-0", lambda w: evaluate(w, "--limit", "0"), "--limit, value 0: must be >= 1"),
    ("evaluate-device-tpu", lambda w: evaluate(w, "--device", "tpu"), "--device, value 'tpu': expected cpu or cuda"),
    ("evaluate-workers-0", lambda w: evaluate(w, "--workers", "0"), "--workers: value 0: must be >= 1"),
    # train evaluate: outputs over inputs
    ("evaluate-out-is-checkpoint", lambda w: evaluate(w, out=w.ckpt), "is the input --checkpoint"),
    ("evaluate-out-is-annotations", lambda w: evaluate(w, out=w.data / "annotations.json"),
     "is the input --dataset annotations.json"),
    ("evaluate-out-is-split", lambda w: evaluate(w, out=w.data / "split.json"), "is the input --dataset split.json"),
    ("evaluate-out-in-images", lambda w: evaluate(w, out=w.data / "images" / "m.json"),
     "lies inside the input --dataset images"),
    # train calibrate
    ("calibrate-limit-negative", lambda w: calibrate(w, "--limit", "-1"), "--limit, value -1: must be >= 1"),
    ("calibrate-device-tpu", lambda w: calibrate(w, "--device", "tpu"), "--device, value 'tpu': expected cpu or cuda"),
    ("calibrate-workers-0", lambda w: calibrate(w, "--workers", "0"), "--workers: value 0: must be >= 1"),
    ("calibrate-same-dataset-three-times", lambda w: calibrate(w, datasets=[w.data] * 3),
     "the same dataset as --dataset"),
    ("calibrate-same-dataset-by-symlink",
     lambda w: (os.symlink(w.data, w.root / "link"), calibrate(w, datasets=[w.data, w.root / "link"]))[1],
     "the same dataset as --dataset"),
    ("calibrate-a-copy-of-the-dataset",
     lambda w: (shutil.copytree(w.data, w.root / "copy"), calibrate(w, datasets=[w.data, w.root / "copy"]))[1],
     "(the same folder or the same annotations.json); its craters would count twice"),
    ("calibrate-out-in-images", lambda w: calibrate(w, out=w.data / "images" / "c.pt"),
     "lies inside the input --dataset images"),
    ("calibrate-match-iou-above-0.95", lambda w: calibrate(w, "--match-iou", "1.5"),
     "--match-iou, 1.5: must be a mask IoU in (0, 0.95]"),
    ("calibrate-match-iou-0", lambda w: calibrate(w, "--match-iou", "0"), "--match-iou, 0.0: must be a mask IoU"),
    ("calibrate-empty-split",
     lambda w: (w.edit_json("split.json", lambda s: s.__setitem__("val", [])), calibrate(w, "--split", "val"))[1],
     "field 'val': the split has no images"),
    # train export
    ("export-out-is-markdown", lambda w: export(w, out=w.out / "model.md"),
     "the model card NAME.md would overwrite the exported checkpoint"),
    ("export-out-is-checkpoint", lambda w: export(w, out=w.ckpt), "is the input --checkpoint"),
    ("export-out-is-run-history", lambda w: export(w, out=w.ckpt.parent / "history.json"),
     "is the input --checkpoint's run history.json"),
    ("export-card-is-test-metrics",
     lambda w: export(w, "--test-metrics", w.file("e.md", table3()), out=w.root / "in-files" / "e.pt"),
     "--out (its model card NAME.md)"),
    ("export-test-metrics-missing", lambda w: export(w, "--test-metrics", w.root / "none.json"), "file not found"),
    ("export-test-metrics-not-json", metrics_file("{not json"), "not valid JSON"),
    ("export-test-metrics-no-table3", metrics_file('{"images": 3}'), "field 'table3', value None: missing"),
    ("export-test-metrics-f1-text", metrics_file(table3(f1="high")), "field 'table3.f1', value 'high': expected a number"),
    ("export-test-metrics-nan", metrics_file(table3(recall=float("nan"))), "field 'table3.recall', value nan"),
    ("export-test-metrics-field-missing", metrics_file(json.dumps({"table3": {"f1": 0.5}})),
     "field 'table3.precision': missing"),
    ("export-damaged-run-history", lambda w: ((w.ckpt.parent / "history.json").write_text("[1]"), export(w))[1],
     "history.json: field 'history[0]', value 1: expected an epoch record"),
    # train cda: config values (--set and the config file)
    ("cda-momentum-nan", lambda w: cda(w, "--set", "optim.momentum=.nan"), "--set: field 'optim.momentum', value nan"),
    ("cda-warmup-factor-nan", lambda w: cda(w, "--set", "optim.warmup_factor=.nan"),
     "--set: field 'optim.warmup_factor', value nan"),
    ("cda-weight-decay-negative", lambda w: cda(w, "--set", "optim.weight_decay=-1"),
     "--set: field 'optim.weight_decay', value -1.0"),
    ("cda-lr-1e308", lambda w: cda(w, "--set", "optim.lr=1e308"), "--set: field 'optim.lr', value 1e+308"),
    ("cda-seed-1e23", lambda w: cda(w, "--set", "seed=1e23"), "--set: field 'seed', value 1e+23: is not an integer"),
    ("cda-seed-10-to-the-23", lambda w: cda(w, "--set", f"seed={10**23}"), "--set: field 'seed', value 1000"),
    ("cda-aspect-ratios-empty", lambda w: cda(w, "--set", "model.aspect_ratios=[]"),
     "--set: field 'model.aspect_ratios', value []: needs at least one aspect ratio"),
    ("cda-nms-nan", lambda w: cda(w, "--set", "model.box_nms_thresh=.nan"), "--set: field 'model.box_nms_thresh', value nan"),
    ("cda-anchor-negative", lambda w: cda(w, "--set", "model.anchor_sizes_px=[-8,16,32,64,128]"),
     "--set: field 'model.anchor_sizes_px[0]', value -8.0"),
    ("cda-score-threshold-2", lambda w: cda(w, "--set", "model.box_score_thresh=2.0"),
     "--set: field 'model.box_score_thresh', value 2.0"),
    ("cda-rpn-pre-nms-test-0", lambda w: cda(w, "--set", "model.rpn_pre_nms_top_n_test=0"),
     "--set: field 'model.rpn_pre_nms_top_n_test', value 0: must be >= 1"),
    ("cda-config-file-momentum-nan", config_file("optim:\n  momentum: .nan\n"), "cfg.yaml: field 'optim.momentum', value nan"),
    ("cda-config-file-lr-huge", config_file("optim:\n  lr: 1.0e+308\n"), "cfg.yaml: field 'optim.lr', value 1e+308"),
    ("cda-config-file-batch-0", config_file("batch_size: 0\n"), "cfg.yaml: field 'batch_size', value 0: must be >= 1"),
    # train cda: the dataset and the run folder
    ("cda-empty-validation-split", empty_val_split, "field 'val': the validation split has no images"),
    ("cda-out-is-the-dataset", lambda w: cda(w, out=w.data), "holds the input --dataset"),
    ("cda-out-is-the-images", lambda w: cda(w, out=w.data / "images"), "is the input --dataset images"),
    ("cda-resume-on-another-dataset", other_dataset_resume, "the run was trained on another dataset"),
    ("cda-image-smaller-than-its-masks", small_png, "size 128x128 px, but its crater masks in"),
    ("cda-truncated-png", truncated_png, "truncated PNG"),
    ("cda-png-with-a-flipped-byte", flipped_byte_png, "fails its CRC"),
    ("cda-png-claiming-20000-px", huge_png, "size, 20000x20000 px: 400 Mpx exceeds the image limit"),
]


def snapshot(root: Path) -> dict[str, tuple]:
    """Every path under ``root`` with its size and modification time (folders as None)."""
    return {str(p.relative_to(root)): ((p.stat().st_size, p.stat().st_mtime_ns) if p.is_file() else None)
            for p in sorted(root.rglob("*"))}


@pytest.mark.parametrize("name, build, fragment", CASES, ids=[case[0] for case in CASES])
def test_a_bad_input_gives_one_error_line_exit_2_and_writes_nothing(name, build, fragment, smoke_dataset, smoke_run,
                                                                    tmp_path, run_cli):
    from training.cli import app

    world = World(tmp_path, smoke_dataset, smoke_run)
    argv = build(world)
    before = snapshot(tmp_path)
    code, stdout, err = run_cli(app, argv)
    assert code == 2, (stdout, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    assert fragment in lines[0], lines[0]
    assert "libpng" not in err and "Traceback" not in err
    assert snapshot(tmp_path) == before


# ----------------------------------------------------------------------------- disk full
def full_disk(exc_path: str = "disk"):
    def fail(*args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), exc_path)
    return fail


def test_train_cda_on_a_full_disk_names_the_file_and_leaves_no_run_folder(smoke_dataset, smoke_run, tmp_path, run_cli,
                                                                          monkeypatch):
    import training.train as train_module
    from training.cli import app

    monkeypatch.setattr(train_module, "atomic_write_json", full_disk())
    world = World(tmp_path, smoke_dataset, smoke_run)
    code, _, err = run_cli(app, cda(world, out=world.out / "run"))
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {world.out / 'run' / 'manifest.json'}: cannot be written: "
                                                   "No space left on device"), lines
    assert list(world.out.iterdir()) == []


def test_train_export_whose_card_hits_a_full_disk_keeps_neither_file(smoke_dataset, smoke_run, tmp_path, run_cli,
                                                                     monkeypatch):
    import training.checkpoint
    from training.cli import app

    monkeypatch.setattr(training.checkpoint, "atomic_write_text", full_disk())  # the card's writer, as imported there
    world = World(tmp_path, smoke_dataset, smoke_run)
    code, _, err = run_cli(app, export(world))
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {world.out / 'e.md'}: cannot be written: "
                                                   "No space left on device"), lines
    assert list(world.out.iterdir()) == []


@pytest.fixture
def small_filesystem(tmp_path):
    """A 1 MiB tmpfs (root only; skipped where it cannot be mounted), unmounted afterwards."""
    mount = tmp_path / "small"
    mount.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a tmpfs needs root")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mount)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.decode().strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", str(mount)], check=False)


def test_train_export_onto_a_full_filesystem_names_the_path_and_leaves_nothing(small_filesystem, smoke_dataset,
                                                                               smoke_run, tmp_path, run_cli):
    """A real ENOSPC: the slim smoke checkpoint (about 7 MB) cannot fit on a 1 MiB filesystem."""
    from training.cli import app

    world = World(tmp_path, smoke_dataset, smoke_run)
    out = small_filesystem / "e.pt"
    code, _, err = run_cli(app, export(world, out=out))
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {out}: cannot be written: No space left on device"), lines
    assert list(small_filesystem.iterdir()) == []  # no half-written file, no temporary file


# ----------------------------------------------------------------------------- legitimate neighbours
def test_train_calibrate_writes_no_temporary_file_anywhere(smoke_run, smoke_dataset, tmp_path, monkeypatch):
    """Before the fix the uncalibrated copy (3.7 MB) went to /tmp and stayed there when the run was killed.
    The fits are raw whatever the checkpoint holds, so no copy is needed."""
    import tempfile

    from training.checkpoint import load_checkpoint
    from training.evaluation import calibrate_checkpoint

    scratch = tmp_path / "tmp"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))
    out = tmp_path / "out" / "c.pt"
    bias = calibrate_checkpoint(smoke_run / "best.pt", smoke_dataset, out, split="all", progress=False,
                                min_true_positives=1)
    assert list(scratch.iterdir()) == []
    assert sorted(p.name for p in out.parent.iterdir()) == ["c.pt"]  # nothing beside it either
    assert load_checkpoint(out)["ellipse_bias"]["x_px"] == bias["x_px"]


def test_a_float_tiff_with_a_nan_patch_keeps_the_rest_of_the_image(tmp_path):
    """NaN is missing data: the patch becomes flat (the median of the valid pixels) and every other
    pixel keeps its value; before the fix the NaN spread through the network and blanked the image."""
    from training.data import load_image

    rng = np.random.default_rng(3)
    image = rng.uniform(0.2, 0.8, (64, 64)).astype(np.float32)
    holed = image.copy()
    holed[10:20, 30:40] = np.nan
    path = tmp_path / "frame.tif"
    tifffile.imwrite(path, holed)
    loaded = load_image(path)
    assert np.isfinite(loaded).all()
    outside = np.isfinite(holed)
    np.testing.assert_array_equal(loaded[outside], image[outside])
    np.testing.assert_array_equal(loaded[10:20, 30:40], np.median(image[outside]))


def test_an_all_nan_tiff_is_refused_with_one_line(tmp_path):
    from training.data import load_image

    path = tmp_path / "void.tif"
    tifffile.imwrite(path, np.full((16, 16), np.nan, np.float32))
    with pytest.raises(InputError, match="void.tif: every pixel is NaN"):
        load_image(path)


def test_a_png_over_the_pixel_limit_is_refused_before_decoding(tmp_path):
    from stella.io.png import max_image_pixels
    from training.data import load_image

    path = tmp_path / "huge.png"
    path.write_bytes(png_claiming(20000, 20000))
    assert 20000 * 20000 > max_image_pixels()
    with pytest.raises(InputError, match="size, 20000x20000 px: 400 Mpx exceeds the image limit"):
        load_image(path)
