"""``datagen dataset`` / ``render`` / ``masks`` / ``preview`` end to end on a tiny config, and the pose sampler."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from datagen import cli_images
from datagen.dataset import SplitConfig, load_dataset_config, make_split
from datagen.random_poses import RandomPoseConfig, poses_from_table, sample_random_poses
from stella.errors import InputError
from stella.geometry import MOON_RADIUS_M, boresight_sphere_intersection, off_nadir_angle
from stella.io import read_table
from stella.io.spice import kernel_pool

CONFIGS = Path(__file__).resolve().parents[2] / "configs"

# Pose tables stamp et_s through the SPICE pool in-process: build the default kernels into a
# fresh cache folder (tests/conftest.py), never the user's.
pytestmark = pytest.mark.usefixtures("isolated_stella_cache")


def make_app() -> typer.Typer:
    app = typer.Typer(add_completion=False)

    @app.callback()
    def _group() -> None:
        """datagen (test app; the real one registers the same commands)."""

    cli_images.register(app)
    return app


TINY = ["--set", "camera.width_px=64", "--set", "camera.height_px=64", "--set", "poses.count=4",
        "--set", "catalogue.synthetic.region_deg=[-5,5,-5,5]", "--set", "catalogue.synthetic.min_diameter_km=4.0",
        "--set", "masks.min_b_px=1.0"]


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    root = tmp_path_factory.mktemp("smoke")
    runner = CliRunner()
    env = {"STELLA_CACHE_DIR": str(root / "cache")}
    out = root / "data"
    result = runner.invoke(make_app(), ["dataset", "--config", str(CONFIGS / "smoke.yaml"), "--out", str(out), *TINY],
                           env=env)
    assert result.exit_code == 0, result.output
    return runner, env, out, result.output


def test_smoke_dataset_folder_is_complete(smoke):
    _, _, out, output = smoke
    for name in ("camera.json", "poses.parquet", "gt_ellipses.parquet", "annotations.json", "split.json",
                 "manifest.json", "catalogue.parquet"):
        assert (out / name).is_file(), name
    ids = read_table(out / "poses.parquet")["image_id"].to_pylist()
    assert ids == [0, 1, 2, 3]
    for image_id in ids:
        image = cv2.imread(str(out / "images" / f"{image_id:06d}.png"), cv2.IMREAD_UNCHANGED)
        assert image.shape == (64, 64) and image.dtype == np.uint8 and image.mean() > 20
    split = json.loads((out / "split.json").read_text())
    assert sorted(split["train"] + split["val"] + split["test"]) == ids
    assert len(split["train"]) == 2  # round(0.6 * 4)
    coco = json.loads((out / "annotations.json").read_text())
    gt = read_table(out / "gt_ellipses.parquet")
    assert len(coco["annotations"]) == gt.num_rows > 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["counts"]["rendered"] == 4 and manifest["config"]["camera"]["width_px"] == 64
    assert "4 images (4 rendered" in output


def test_rerun_keeps_existing_images(smoke):
    runner, env, out, _ = smoke
    before = (out / "images" / "000002.png").read_bytes()
    result = runner.invoke(make_app(), ["dataset", "--config", str(CONFIGS / "smoke.yaml"), "--out", str(out), *TINY],
                           env=env)
    assert result.exit_code == 0, result.output
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["counts"]["rendered"] == 0 and manifest["counts"]["kept_existing_images"] == 4
    assert (out / "images" / "000002.png").read_bytes() == before


def test_masks_command_names_a_corrupt_image_and_preview_draws(smoke, tmp_path):
    runner, env, out, _ = smoke
    # A copy of the dataset whose image 1 was replaced by an external renderer's broken file.
    copy = tmp_path / "external"
    (copy / "images").mkdir(parents=True)
    for name in ("poses.parquet", "camera.json"):
        (copy / name).write_bytes((out / name).read_bytes())
    for image_id in (0, 2, 3):
        name = f"{image_id:06d}.png"
        (copy / "images" / name).write_bytes((out / "images" / name).read_bytes())
    (copy / "images" / "000001.png").write_bytes(b"garbage")
    result = runner.invoke(make_app(), ["masks", "--dataset", str(copy), "--catalogue", str(out / "catalogue.parquet"),
                                        "--set", "min_b_px=1.0"], env=env)
    assert result.exit_code == 0, result.output
    assert "000001.png: not a PNG file (no PNG signature); image skipped" in result.output and "libpng" not in result.output
    coco = json.loads((copy / "annotations.json").read_text())
    assert [im["id"] for im in coco["images"]] == [0, 2, 3]
    # The same ground truth as the dataset's own for the images in both.
    ours = read_table(out / "gt_ellipses.parquet").to_pydict()
    theirs = read_table(copy / "gt_ellipses.parquet").to_pydict()
    keep = [i for i, image_id in enumerate(ours["image_id"]) if image_id != 1]
    assert theirs["crater_id"] == [ours["crater_id"][i] for i in keep]

    preview = tmp_path / "preview.png"
    result = runner.invoke(make_app(), ["preview", str(out), "--image-id", "0", "--out", str(preview)])
    assert result.exit_code == 0, result.output
    drawn = cv2.imread(str(preview), cv2.IMREAD_COLOR)
    assert drawn.shape == (64, 64, 3)
    n_craters = ours["image_id"].count(0)
    coloured = np.abs(drawn[..., 2].astype(int) - drawn[..., 0].astype(int)) > 60
    assert (coloured.sum() > 0) == (n_craters > 0)
    assert n_craters >= 5
    # The drawing sits on the ground truth: the pixel nearest each GT centre has the centre dot's
    # colour (preview.CENTRE_COLOUR_BGR = (60, 60, 255): red, little green; the outline is yellow,
    # (40, 220, 255)), and the coloured pixels lie on a GT outline or centre dot.
    rows = [i for i, image_id in enumerate(ours["image_id"]) if image_id == 0]
    ellipses = np.array([[ours[c][i] for c in ("x_px", "y_px", "a_px", "b_px", "theta_rad")] for i in rows])
    cx, cy = np.rint(ellipses[:, 0]).astype(int), np.rint(ellipses[:, 1]).astype(int)
    in_image = (cx >= 0) & (cx < 64) & (cy >= 0) & (cy < 64)
    assert in_image.sum() >= 5
    centre_pixels = drawn[cy[in_image], cx[in_image]].astype(int)  # BGR
    centre_coloured = (centre_pixels[:, 2] > 150) & (centre_pixels[:, 1] < 150)
    assert centre_coloured.mean() >= 0.9, centre_pixels
    phase = np.linspace(0.0, 2.0 * np.pi, 360, endpoint=False)
    marks = [ellipses[:, :2]]  # the centre dots, then points on every outline
    for x, y, a, b, t in ellipses:
        marks.append(np.column_stack([x + a * np.cos(phase) * np.cos(t) - b * np.sin(phase) * np.sin(t),
                                      y + a * np.cos(phase) * np.sin(t) + b * np.sin(phase) * np.cos(t)]))
    marks = np.vstack(marks)
    v, u = np.nonzero(coloured)
    distance = np.min(np.hypot(u[:, None] - marks[None, :, 0], v[:, None] - marks[None, :, 1]), axis=1)
    assert np.mean(distance <= 1.5) >= 0.95 and distance.max() < 2.5, (np.mean(distance <= 1.5), distance.max())


def test_bad_config_value_is_one_line_naming_the_field(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("poses:\n  random:\n    off_nadir_deg: [95]\n")
    with pytest.raises(InputError, match=r"bad.yaml: field 'poses.random.off_nadir_deg', value \[95.0\]"):
        load_dataset_config(bad)
    unknown = tmp_path / "unknown.yaml"
    unknown.write_text("render:\n  colour: red\n")
    with pytest.raises(InputError, match="unknown key 'render.colour'"):
        load_dataset_config(unknown)


def test_shipped_configs_load():
    plus = load_dataset_config(CONFIGS / "cresent_plus.yaml")
    assert plus.poses.count == 9595 and plus.poses.random.off_nadir_deg == tuple(float(a) for a in range(20, 70, 5))
    assert (plus.split.train, plus.split.val, plus.split.test) == (0.6, 0.2, 0.2)
    for name in ("cresent365_dataset.yaml", "cresent365.yaml"):
        c365 = load_dataset_config(CONFIGS / name)
        assert c365.poses.source == "orbit" and c365.poses.orbit_config.endswith("cresent365.yaml")
        assert c365.split.test == 1.0


def test_random_poses_follow_the_cresent_plus_recipe():
    config = RandomPoseConfig()
    table = sample_random_poses(config, 40, np.random.default_rng(1))
    poses = poses_from_table(table)
    altitude = np.linalg.norm(poses.position_moon, axis=1) - MOON_RADIUS_M
    np.testing.assert_allclose(altitude, 100e3, atol=1e-6)
    off = np.degrees(off_nadir_angle(poses.position_moon, poses.R_moon_from_cam))
    np.testing.assert_allclose(off, np.resize(np.arange(20.0, 70.0, 5.0), 40), atol=1e-9)
    ground, hit = boresight_sphere_intersection(poses.position_moon, poses.R_moon_from_cam)
    assert hit.all()
    phi = np.degrees(np.arccos(np.sum(ground / MOON_RADIUS_M * poses.sun_moon, axis=1)))
    np.testing.assert_allclose(phi, table["solar_angle_deg"].to_numpy(), atol=1e-9)
    assert (phi >= 20.0).all() and (phi <= 60.0).all()
    again = sample_random_poses(config, 40, np.random.default_rng(1))
    assert again.equals(table)


def test_a_multi_scale_sampler_draws_altitudes_log_uniformly_in_its_range_and_leaves_the_rest_as_before():
    angles = (0.0, 20.0, 40.0, 60.0)  # 65 deg misses the Moon from 200 km (its limb is 63.7 deg off nadir)
    fixed = RandomPoseConfig(off_nadir_deg=angles)
    ranged = RandomPoseConfig(off_nadir_deg=angles, altitude_range_km=(30.0, 200.0))
    table = sample_random_poses(ranged, 400, np.random.default_rng(1))
    poses = poses_from_table(table)
    altitude = np.linalg.norm(poses.position_moon, axis=1) - MOON_RADIUS_M
    np.testing.assert_allclose(table["altitude_m"].to_numpy(), altitude, rtol=1e-9)
    assert altitude.min() >= 30e3 and altitude.max() <= 200e3
    # log-uniform: each half of the log range holds about half the poses (30-77.5 km and 77.5-200 km)
    lower = np.mean(altitude < np.sqrt(30e3 * 200e3))
    assert 0.42 < lower < 0.58
    # the other draws are those of the fixed-altitude sampler: same headings, places, Sun
    base = sample_random_poses(fixed, 400, np.random.default_rng(1))
    np.testing.assert_allclose(table["solar_angle_deg"].to_numpy(), base["solar_angle_deg"].to_numpy())
    up = poses.position_moon / np.linalg.norm(poses.position_moon, axis=1, keepdims=True)
    base_pos = poses_from_table(base).position_moon
    np.testing.assert_allclose(up, base_pos / np.linalg.norm(base_pos, axis=1, keepdims=True), atol=1e-12)


def test_a_reversed_altitude_range_is_refused_naming_the_field(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("poses:\n  random:\n    altitude_range_km: [200, 30]\n")
    with pytest.raises(InputError, match=r"bad.yaml: field 'poses.random.altitude_range_km', value \[200.0, 30.0\]"):
        load_dataset_config(bad)


def test_random_pose_et_is_the_ephemeris_time_of_its_utc_stamp(smoke):
    # docs/conventions.md "Time": et_s is SPICE ET (TDB s past J2000) of epoch_utc, through the pool's
    # leap seconds (2025: ET - UTC = 69.184 s + the TDB - TT term, < 2 ms).
    _, _, out, _ = smoke
    tables = [read_table(out / "poses.parquet"),
              sample_random_poses(RandomPoseConfig(), 5, np.random.default_rng(2)),
              sample_random_poses(RandomPoseConfig(), 3, np.random.default_rng(3), first_image_id=9590)]
    with kernel_pool() as pool:
        for table in tables:
            assert table.num_rows > 0
            expected = np.array([pool.utc_to_et(utc) for utc in table["epoch_utc"].to_pylist()])
            error = np.abs(table["et_s"].to_numpy() - expected)
            assert error.max() < 1e-3, (table["epoch_utc"].to_pylist(), error)


def test_split_is_seeded_and_complete():
    ids = np.arange(100, 200)
    a = make_split(ids, SplitConfig(), seed=3)
    assert [len(a[k]) for k in ("train", "val", "test")] == [60, 20, 20]
    assert sorted(a["train"] + a["val"] + a["test"]) == ids.tolist()
    assert make_split(ids, SplitConfig(), seed=3) == a != make_split(ids, SplitConfig(), seed=4)


def test_world_overrides_render_and_label_a_config_in_the_moon_world_and_leave_legacy_as_it_is():
    from datagen.dataset import world_overrides
    from datagen.render import MOON_RENDER_SETTINGS
    from stella.errors import ConfigError

    assert world_overrides("legacy") == []
    moon = load_dataset_config(CONFIGS / "cresent365_dataset.yaml", world_overrides("moon"))
    legacy = load_dataset_config(CONFIGS / "cresent365_dataset.yaml", world_overrides("legacy"))
    assert (moon.render.world, moon.masks.world) == ("moon", "moon")
    assert (legacy.render.world, legacy.masks.world) == ("legacy", "legacy")
    for key, value in MOON_RENDER_SETTINGS.items():
        assert getattr(moon.render, key) == value
    with pytest.raises(ConfigError, match="field 'world', value 'mars'"):
        world_overrides("mars")


def test_the_moon_training_dataset_config_is_multi_scale_and_labels_the_moon_world():
    config = load_dataset_config(CONFIGS / "moon_train.yaml")
    assert config.poses.random.altitude_range_km == (30.0, 200.0)
    assert (config.render.world, config.masks.world) == ("moon", "moon")


def test_a_moon_world_dataset_carries_the_moon_catalogue_and_its_relief(tmp_path):
    from datagen.dataset import world_overrides

    runner = CliRunner()
    env = {"STELLA_CACHE_DIR": str(tmp_path / "cache")}
    moon_sets = [arg for item in world_overrides("moon") for arg in ("--set", item)]
    out = tmp_path / "moon"
    result = runner.invoke(make_app(), ["dataset", "--config", str(CONFIGS / "smoke.yaml"), "--out", str(out), *TINY,
                                        *moon_sets], env=env)
    assert result.exit_code == 0, result.output
    meta = json.loads((out / "catalogue.meta.json").read_text())
    assert meta["world"] == "moon" and meta["highland_relief"]["slope"] > 0
    legacy = tmp_path / "legacy"
    result = runner.invoke(make_app(), ["dataset", "--config", str(CONFIGS / "smoke.yaml"), "--out", str(legacy),
                                        *TINY], env=env)
    assert result.exit_code == 0, result.output
    assert "highland_relief" not in json.loads((legacy / "catalogue.meta.json").read_text())
    # The same craters; the moon copy's rim heights are on the moon terrain.
    moon_rims, legacy_rims = (read_table(folder / "catalogue.parquet")["rim_height_m"].to_numpy() for folder in (out, legacy))
    assert moon_rims.shape == legacy_rims.shape and not np.allclose(moon_rims, legacy_rims)
    # highland_relief: false keeps the world of before (the legacy catalogue).
    before = tmp_path / "before"
    result = runner.invoke(make_app(), ["dataset", "--config", str(CONFIGS / "smoke.yaml"), "--out", str(before), *TINY,
                                        *moon_sets, "--set", "catalogue.synthetic.highland_relief=false"], env=env)
    assert result.exit_code == 0, result.output
    assert (before / "catalogue.parquet").read_bytes() == (legacy / "catalogue.parquet").read_bytes()
