"""``stella detect --images`` on real-style inputs: colour and any size, run in tiles, equal to the whole-image path."""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from stella.cli import app as stella_app
from stella.cli_support import run_app
from stella.detect import detect_images, images_of_dataset
from stella.io.dataset import Dataset
from training.tiles import TileSettings

ROOT = Path(__file__).resolve().parents[1]
CHECKPOINT = ROOT / "checkpoints" / "cda_cpu.pt"


@pytest.fixture(scope="module")
def smoke_images(tmp_path_factory):
    """Four 256 px renders of the smoke dataset."""
    from datagen.cli import app as datagen_app

    root = tmp_path_factory.mktemp("detect_real")
    old = os.environ.get("STELLA_CACHE_DIR")
    os.environ["STELLA_CACHE_DIR"] = str(root / "cache")
    try:
        with pytest.raises(SystemExit) as info:
            run_app(datagen_app, ["dataset", "--config", str(ROOT / "configs" / "smoke.yaml"), "--out",
                                  str(root / "data"), "--limit", "4", "--no-progress"])
        assert info.value.code in (0, None)
        yield root, images_of_dataset(Dataset(root / "data"))
    finally:
        if old is None:
            os.environ.pop("STELLA_CACHE_DIR", None)
        else:
            os.environ["STELLA_CACHE_DIR"] = old


def _table(path: Path) -> dict[str, np.ndarray]:
    return {k: np.asarray(v) for k, v in pq.read_table(path).to_pydict().items()}


def test_one_tile_gives_exactly_the_whole_image_detections(smoke_images, tmp_path):
    _, items = smoke_images
    whole = detect_images(CHECKPOINT, items, tmp_path / "whole.parquet", progress=False)
    tiled = detect_images(CHECKPOINT, items, tmp_path / "tiled.parquet", progress=False, tiling=TileSettings())
    assert tiled.n_detections == whole.n_detections
    assert whole.n_detections > 20
    assert pq.read_table(tmp_path / "tiled.parquet").equals(pq.read_table(tmp_path / "whole.parquet"))
    manifest = json.loads((tmp_path / "tiled.manifest.json").read_text())
    assert manifest["config"]["tiling"] == [1024, 128, 1.0]


def test_a_colour_mosaic_in_tiles_finds_each_images_craters_where_they_are(smoke_images, tmp_path):
    root, items = smoke_images
    per_image = detect_images(CHECKPOINT, items, tmp_path / "parts.parquet", progress=False)
    grey = [cv2.imread(str(path), cv2.IMREAD_UNCHANGED) for _, path in items]
    mosaic = np.block([[grey[0], grey[1]], [grey[2], grey[3]]])
    folder = tmp_path / "real"
    folder.mkdir()
    assert cv2.imwrite(str(folder / "mosaic.png"), cv2.merge([mosaic, mosaic, mosaic]))  # colour, 512 x 512
    with pytest.raises(SystemExit) as info:
        run_app(stella_app, ["detect", "--checkpoint", str(CHECKPOINT), "--images", str(folder), "--out",
                             str(tmp_path / "mosaic.parquet"), "--tile", "256", "--overlap", "0", "--no-progress"])
    assert info.value.code in (0, None)
    found = _table(tmp_path / "mosaic.parquet")
    parts = _table(tmp_path / "parts.parquet")
    shift = {items[k][0]: ((k % 2) * 256, (k // 2) * 256) for k in range(4)}
    expected = np.array([[x + shift[i][0], y + shift[i][1], a, b] for i, x, y, a, b in
                         zip(parts["image_id"], parts["x_px"], parts["y_px"], parts["a_px"], parts["b_px"])])
    got = np.column_stack([found["x_px"], found["y_px"], found["a_px"], found["b_px"]])
    # Tiles of exactly one render each: every detection of the mosaic is one of that render's, moved.
    assert per_image.n_detections > 20 and abs(len(got) - len(expected)) <= 0.02 * len(expected)
    distance = np.abs(got[:, None, :] - expected[None, :, :]).max(axis=2).min(axis=1)
    assert np.all(distance < 1e-6)


def test_bad_tile_settings_are_one_line_each(smoke_images, tmp_path, capsys):
    root, items = smoke_images
    for flags, fragment in ((["--tile", "8"], "--tile, 8: must lie in [64, 8192] px"),
                            (["--tile", "256", "--overlap", "256"], "--overlap, 256: must lie in [0, --tile) px"),
                            (["--scale", "0"], "--scale, 0.0: must lie in [1/64, 16]"),
                            (["--pyramid", "9"], "--pyramid, 9: must be a whole number of levels in [1, 8]"),
                            (["--level-thresholds", "0.6,x"], "--level-thresholds, '0.6,x': 'x' is not a number"),
                            (["--level-thresholds", "0.6,1.5"], "--level-thresholds, '0.6,1.5': 1.5 must lie in [0, 1]"),
                            (["--level-thresholds", "0.6,0.8", "--pyramid", "3"],
                             "--level-thresholds, '0.6,0.8': 2 thresholds for --pyramid 3 (give one per level)"),
                            (["--level-thresholds", "0.6,0.8", "--threshold", "0.5"],
                             "--threshold, 0.5: give it or --level-thresholds (whose first value is the finest "
                             "level's threshold), not both"),
                            (["--pyramid", "2", "--handoff", "1"], "--handoff, 1.0: must lie in [2, 256] px")):
        with pytest.raises(SystemExit) as info:
            run_app(stella_app, ["detect", "--checkpoint", str(CHECKPOINT), "--images", str(items[0][1].parent),
                                 "--out", str(tmp_path / "x.parquet"), "--no-progress", *flags])
        err = capsys.readouterr().err.strip().splitlines()
        assert info.value.code == 2 and err == [f"error: {fragment}"]
        assert not (tmp_path / "x.parquet").exists()


def test_a_pyramid_run_names_its_levels_in_the_manifest_and_keeps_the_single_level_craters(smoke_images, tmp_path):
    _, items = smoke_images
    one = detect_images(CHECKPOINT, items, tmp_path / "one.parquet", progress=False, tiling=TileSettings())
    detect_images(CHECKPOINT, items, tmp_path / "two.parquet", progress=False, tiling=TileSettings(levels=2))
    manifest = json.loads((tmp_path / "two.manifest.json").read_text())
    assert manifest["config"]["tiling"] == [1024, 128, 1.0, 2]
    single, pyramid = _table(tmp_path / "one.parquet"), _table(tmp_path / "two.parquet")
    from training.tiles import PYRAMID_HANDOFF_PX

    def rows(t, sel):
        return np.column_stack([t["image_id"][sel], t["x_px"][sel], t["y_px"][sel], t["a_px"][sel]])

    # Below the handoff size every pyramid crater is one of the full-scale level's, unchanged; nearly all
    # of those are kept (only a better-scored half-scale crater over the same box can drop one).
    small_single = rows(single, single["a_px"] < PYRAMID_HANDOFF_PX)
    small_pyramid = rows(pyramid, pyramid["a_px"] < PYRAMID_HANDOFF_PX)
    distance = np.abs(small_pyramid[:, None, :] - small_single[None, :, :]).max(axis=2)
    assert one.n_detections > 20 and np.all(distance.min(axis=1) < 1e-9)
    assert len(small_pyramid) >= 0.9 * len(small_single)


def test_stella_evaluate_s_pyramid_detections_are_stella_detect_s(smoke_images, tmp_path):
    # evaluate_and_detect reuses its metric run of the network as the pyramid's finest level: the
    # table it writes is the one `stella detect --pyramid 2` writes, and its metrics stay one level's.
    from stella.detect import evaluate_and_detect

    root, items = smoke_images
    from training.inference import sun_in_images

    detect_images(CHECKPOINT, items, tmp_path / "detect.parquet", progress=False, tiling=TileSettings(levels=2),
                  sun=sun_in_images(Dataset(root / "data").poses))
    both = evaluate_and_detect(CHECKPOINT, root / "data", tmp_path / "both.parquet", progress=False, pyramid=2)
    single = evaluate_and_detect(CHECKPOINT, root / "data", tmp_path / "single.parquet", progress=False)
    pyramid, alone = _table(tmp_path / "both.parquet"), _table(tmp_path / "detect.parquet")
    assert both["detect"]["pyramid_levels"] == 2 and single["detect"]["pyramid_levels"] == 1
    assert both["detect"]["detections"] != single["detect"]["detections"]
    for column in ("image_id", "x_px", "y_px", "a_px", "b_px", "theta_rad", "score"):
        np.testing.assert_allclose(pyramid[column], alone[column], rtol=0, atol=1e-9, err_msg=column)
    assert both["table3"] == single["table3"]
    with pytest.raises(Exception, match="--pyramid, 9"):
        evaluate_and_detect(CHECKPOINT, root / "data", tmp_path / "x.parquet", progress=False, pyramid=9)


def test_level_thresholds_hold_each_level_to_its_own_and_evaluate_writes_what_detect_writes(smoke_images, tmp_path):
    # The finest level at the checkpoint's threshold, the half-scale level at a far stricter one: every
    # crater the merge keeps from the half-scale window passes the strict threshold, the finest
    # level's craters are untouched, and `stella evaluate`'s detections equal `stella detect`'s.
    from stella.detect import evaluate_and_detect
    from training.checkpoint import load_checkpoint
    from training.inference import sun_in_images
    from training.tiles import PYRAMID_HANDOFF_PX

    root, items = smoke_images
    sun = sun_in_images(Dataset(root / "data").poses)
    t0 = float(load_checkpoint(CHECKPOINT)["threshold"])
    strict = 0.965  # between the scores of the few half-scale craters of these renders
    detect_images(CHECKPOINT, items, tmp_path / "one.parquet", progress=False, tiling=TileSettings(levels=2), sun=sun)
    detect_images(CHECKPOINT, items, tmp_path / "two.parquet", progress=False, sun=sun,
                  tiling=TileSettings(levels=2, thresholds=(t0, strict)))
    manifest = json.loads((tmp_path / "two.manifest.json").read_text())
    assert manifest["config"]["tiling"] == [1024, 128, 1.0, 2, {"level_thresholds": [t0, strict]}]
    same, per_level = _table(tmp_path / "one.parquet"), _table(tmp_path / "two.parquet")
    large_same = same["a_px"] >= PYRAMID_HANDOFF_PX
    large = per_level["a_px"] >= PYRAMID_HANDOFF_PX
    assert (same["score"][large_same] < strict).sum() > 0  # the strict threshold has craters to drop
    assert np.all(per_level["score"][large] >= strict) and large.sum() < large_same.sum()
    # Below the handoff: finest-level craters only (each one of the one-level run's), and every one that
    # the same-threshold pyramid kept is kept (fewer strict coarse craters suppress fewer of them).
    detect_images(CHECKPOINT, items, tmp_path / "single.parquet", progress=False, tiling=TileSettings(), sun=sun)
    single = _table(tmp_path / "single.parquet")
    columns = ("image_id", "x_px", "y_px", "a_px")
    small = np.column_stack([per_level[k][~large] for k in columns])
    small_same = np.column_stack([same[k][~large_same] for k in columns])
    small_single = np.column_stack([single[k][single["a_px"] < PYRAMID_HANDOFF_PX] for k in columns])
    assert np.all(np.abs(small[:, None, :] - small_single[None, :, :]).max(axis=2).min(axis=1) < 1e-9)
    assert np.all(np.abs(small_same[:, None, :] - small[None, :, :]).max(axis=2).min(axis=1) < 1e-9)
    both = evaluate_and_detect(CHECKPOINT, root / "data", tmp_path / "both.parquet", progress=False, pyramid=2,
                               level_thresholds=(t0, strict))
    written = _table(tmp_path / "both.parquet")
    for column in ("image_id", "x_px", "y_px", "a_px", "b_px", "theta_rad", "score"):
        np.testing.assert_allclose(written[column], per_level[column], rtol=0, atol=1e-9, err_msg=column)
    assert both["detect"]["threshold"] == t0
