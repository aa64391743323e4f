"""Labels of the moon world: background craters in gt_ellipses.parquet and COCO, ``in_catalogue`` (issue 20)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from catalogue_tools.build import SyntheticWorldConfig, synthetic_catalogue_path
from catalogue_tools.synthetic import BACKGROUND_ID_FLAG
from datagen.masks import MaskConfig, image_ground_truth, read_catalogue_craters, write_ground_truth
from datagen.random_poses import RandomPoseConfig, sample_random_poses
from datagen.terrain_sampling import load_terrain
from stella.geometry import Camera
from stella.io import read_table
from stella.io.readers import poses_from_table, read_gt_ellipses

pytestmark = pytest.mark.usefixtures("isolated_stella_cache")


@pytest.fixture(scope="module")
def world():
    path = synthetic_catalogue_path(SyntheticWorldConfig(seed=0, min_diameter_km=2.0, region_deg=(-6, 6, -6, 6)),
                                    progress=False)
    craters, _ = read_catalogue_craters(path)
    table = sample_random_poses(RandomPoseConfig(region_deg=(-2, 2, -2, 2), off_nadir_deg=(30.0,)), 2,
                                np.random.default_rng(3))
    return path, craters, poses_from_table(table, source="poses")


def test_moon_labels_add_background_craters_and_keep_the_catalogue_ones(world):
    path, craters, poses = world
    camera = Camera.from_fov(512, 512, 60.0)
    config = MaskConfig(check_terrain_occlusion=False)
    moon = load_terrain(str(path), world="moon")
    r, R = poses.position_moon[0], poses.R_moon_from_cam[0]
    legacy = image_ground_truth(craters, r, R, camera, config)
    new = image_ground_truth(craters, r, R, camera, config, world=moon)
    # Catalogue labels are exactly the legacy ones (navigation is unaffected).
    assert np.array_equal(new.crater_id[new.in_catalogue], legacy.crater_id)
    assert np.array_equal(new.ellipses[new.in_catalogue], legacy.ellipses)
    background = ~new.in_catalogue
    # At 226 m/px a label needs D >= 2 * 3 px * 226 m = 1.4 km: background labels span 1.4-2 km only (measured 43).
    assert background.sum() > 20
    assert np.all(new.crater_id[background] & BACKGROUND_ID_FLAG)
    assert np.all(new.ellipses[background, 3] >= config.min_b_px)  # the same size filter
    # Same pose again: the same background labels (world-fixed).
    again = image_ground_truth(craters, r, R, camera, config, world=moon)
    assert np.array_equal(again.crater_id, new.crater_id) and np.array_equal(again.ellipses, new.ellipses)


def test_gt_ellipses_has_in_catalogue_and_navigation_reads_catalogue_rows_only(world, tmp_path):
    path, craters, poses = world
    camera = Camera.from_fov(256, 256, 20.0)  # ~140 m/px: background craters of 0.8-2 km are labelled
    config = MaskConfig(check_terrain_occlusion=False, world="moon")
    result = write_ground_truth(tmp_path, poses, camera, craters, config, progress=False, catalogue_path=path)
    table = read_table(tmp_path / "gt_ellipses.parquet")
    flags = table["in_catalogue"].to_numpy(zero_copy_only=False)
    assert flags.dtype == bool and flags.any() and not flags.all()
    image_id, crater_id, _ = read_gt_ellipses(tmp_path / "gt_ellipses.parquet")
    assert image_id.size == int(flags.sum()) and not np.any(crater_id & BACKGROUND_ID_FLAG)
    _, all_ids, _ = read_gt_ellipses(tmp_path / "gt_ellipses.parquet", catalogue_only=False)
    assert all_ids.size == table.num_rows == result.n_annotations
    coco = json.loads((tmp_path / "annotations.json").read_text())
    in_catalogue = [ann["in_catalogue"] for ann in coco["annotations"]]
    assert sum(in_catalogue) == int(flags.sum()) and len(in_catalogue) == table.num_rows


def test_legacy_masks_mark_every_label_as_catalogue(world, tmp_path):
    path, craters, poses = world
    write_ground_truth(tmp_path, poses, Camera.from_fov(256, 256, 60.0), craters, MaskConfig(check_terrain_occlusion=False),
                       progress=False)
    flags = read_table(tmp_path / "gt_ellipses.parquet")["in_catalogue"].to_numpy(zero_copy_only=False)
    assert flags.size > 0 and flags.all()


def _painted_images(images_dir, poses, camera, craters, config, path):
    """Renders stand-ins: faint noise everywhere, and a dark half-disc (a shadow) in every other label."""
    import cv2

    from stella.geometry.conics import rasterize_ellipse

    images_dir.mkdir()
    shadowed = {}
    moon = load_terrain(str(path), world="moon")
    rng = np.random.default_rng(0)
    for row, image_id in enumerate(poses.image_id):
        truth = image_ground_truth(craters, poses.position_moon[row], poses.R_moon_from_cam[row], camera, config,
                                   world=moon)
        image = 0.5 + rng.uniform(-0.02, 0.02, (camera.height_px, camera.width_px))
        cols = np.arange(camera.width_px)[None, :]
        for k in range(0, truth.crater_id.size, 2):
            inside = rasterize_ellipse(truth.ellipses[k], camera.width_px, camera.height_px).astype(bool)
            image[inside & (cols < truth.ellipses[k, 0])] = 0.1
        shadowed[int(image_id)] = set(truth.crater_id[::2].tolist())
        cv2.imwrite(str(images_dir / f"{int(image_id):06d}.png"), np.round(image * 255).astype(np.uint8))
    return shadowed


def test_labels_of_rendered_images_record_contrast_and_drop_the_craters_not_shown(world, tmp_path):
    path, craters, poses = world
    camera = Camera.from_fov(256, 256, 20.0)
    config = MaskConfig(check_terrain_occlusion=False, world="moon")
    shadowed = _painted_images(tmp_path / "images", poses, camera, craters, config, path)
    write_ground_truth(tmp_path, poses, camera, craters, config, images_dir=tmp_path / "images", progress=False,
                       catalogue_path=path)
    table = read_table(tmp_path / "gt_ellipses.parquet")
    contrast = table["contrast"].to_numpy()
    ids = table["crater_id"].to_numpy()
    rows = table["image_id"].to_numpy()
    painted = np.array([int(c) in shadowed[int(i)] for i, c in zip(rows, ids)])
    assert np.all(np.isfinite(contrast)) and painted.any() and (~painted).any()
    # A shadow spreads the grey levels inside; a crater left as plain noise stays near 1 (a painted
    # neighbour's shadow in its surroundings can push it lower, never far above).
    assert np.median(contrast[painted]) > 3.0 and np.median(contrast[~painted]) < 1.3
    coco = json.loads((tmp_path / "annotations.json").read_text())
    assert np.allclose([ann["contrast"] for ann in coco["annotations"]], contrast)

    strict = MaskConfig(check_terrain_occlusion=False, world="moon", min_label_contrast=1.3)
    out = tmp_path / "strict"
    result = write_ground_truth(out, poses, camera, craters, strict, images_dir=tmp_path / "images", progress=False,
                                catalogue_path=path)
    kept = read_table(out / "gt_ellipses.parquet")
    assert kept.num_rows == int((contrast >= 1.3).sum()) == result.n_annotations
    assert result.rejected["not-shown"] == int((contrast < 1.3).sum())
    assert np.all(kept["contrast"].to_numpy() >= 1.3)
    strict_coco = json.loads((out / "annotations.json").read_text())
    assert [ann["id"] for ann in strict_coco["annotations"]] == list(range(1, kept.num_rows + 1))


def test_labels_without_images_have_no_contrast(world, tmp_path):
    path, craters, poses = world
    write_ground_truth(tmp_path, poses, Camera.from_fov(256, 256, 60.0), craters, MaskConfig(check_terrain_occlusion=False),
                       progress=False)
    contrast = read_table(tmp_path / "gt_ellipses.parquet")["contrast"].to_numpy()
    assert contrast.size > 0 and np.all(np.isnan(contrast))
