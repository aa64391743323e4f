"""Ground truth of ``datagen masks``: ellipses, filters, COCO masks, external images."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
from matplotlib.path import Path
from pycocotools import mask as mask_utils

from datagen.masks import (
    REJECT_EMISSION,
    REJECT_OCCLUDED,
    REJECT_RATIO,
    REJECT_RIM_OUTSIDE,
    REJECT_SMALL,
    MaskConfig,
    image_ground_truth,
    rasterize_ellipse,
    write_ground_truth,
    write_masks,
)
from datagen.random_poses import pose_table_from_arrays, poses_from_table
from stella.geometry import (
    MOON_RADIUS_M,
    Camera,
    CraterSet,
    conic_to_ellipse,
    fit_conic,
    make_scene,
    project_points,
    rim_points_moon,
)
from stella.io import read_table

# Pose tables stamp et_s through the SPICE pool in-process: build the default kernels into a
# fresh cache folder (tests/conftest.py), never the user's.
pytestmark = pytest.mark.usefixtures("isolated_stella_cache")

NO_FILTERS = MaskConfig(min_b_px=0.0, max_axis_ratio=100.0, min_rim_fraction_in_image=0.0,
                        max_emission_angle_deg=90.0, check_terrain_occlusion=False)


@pytest.fixture(scope="module")
def scene():
    return make_scene(7, off_nadir_deg=45.0, n_craters=40, camera=Camera.from_fov(128, 128, 60.0),
                      axis_px_range=(3.0, 20.0), axis_ratio_range=(0.6, 1.0))


def test_gt_ellipse_equals_conic_fitted_through_projected_rim_points(scene):
    truth = image_ground_truth(scene.craters, scene.position_moon, scene.R_moon_from_cam,
                               scene.camera, NO_FILTERS)
    assert truth.crater_id.tolist() == scene.craters.crater_id.tolist()  # every crater of the scene is visible
    rims = rim_points_moon(scene.craters.centres_moon, scene.craters.a_m, scene.craters.b_m, scene.craters.theta_rad, n_points=24)
    for k, ell in enumerate(truth.ellipses):
        px, depth = project_points(rims[k], scene.position_moon, scene.R_moon_from_cam, scene.camera)
        assert (depth > 0).all()
        fitted, valid = conic_to_ellipse(fit_conic(px))
        assert valid
        np.testing.assert_allclose(ell[:4], fitted[:4], atol=1e-6)
        if ell[2] - ell[3] > 1e-3:  # theta is defined only for non-circles
            d_theta = (ell[4] - fitted[4] + np.pi / 2) % np.pi - np.pi / 2
            assert abs(d_theta) < 1e-6


def test_filters_min_b_and_rim_fraction(scene):
    cat = scene.craters
    all_truth = image_ground_truth(cat, scene.position_moon, scene.R_moon_from_cam, scene.camera, NO_FILTERS)
    small = MaskConfig(min_b_px=6.0, max_axis_ratio=100.0, min_rim_fraction_in_image=0.0,
                       max_emission_angle_deg=90.0, check_terrain_occlusion=False)
    truth = image_ground_truth(cat, scene.position_moon, scene.R_moon_from_cam, scene.camera, small)
    expected = all_truth.crater_id[all_truth.ellipses[:, 3] >= 6.0]
    assert truth.crater_id.tolist() == expected.tolist()
    assert truth.rejected[REJECT_SMALL] == len(all_truth.crater_id) - len(expected)

    # A crater centred on the image's right edge has about half its rim inside.
    cam = scene.camera
    ray = scene.R_moon_from_cam @ np.array([(cam.width_px - 0.5 - cam.cx_px) / cam.fx_px, 0.0, 1.0])
    ray /= np.linalg.norm(ray)
    b = ray @ scene.position_moon
    t = -b - np.sqrt(b * b - (scene.position_moon @ scene.position_moon - MOON_RADIUS_M ** 2))
    centre = scene.position_moon + t * ray
    edge = CraterSet.from_arrays([1], [centre], [3000.0], [3000.0], [0.0])
    for fraction, kept in ((0.3, True), (0.7, False)):
        config = MaskConfig(min_b_px=0.0, min_rim_fraction_in_image=fraction, max_emission_angle_deg=90.0,
                            check_terrain_occlusion=False)
        truth = image_ground_truth(edge, scene.position_moon, scene.R_moon_from_cam, cam, config)
        assert (truth.crater_id.size == 1) == kept
        if not kept:
            assert truth.rejected[REJECT_RIM_OUTSIDE] == 1


def grazing_view(emission_deg: float, distance_m: float = 200e3, radius_m: float = 30e3):
    """One circular crater at (lat 0, lon 0) seen from ``distance_m`` at ``emission_deg`` from its normal.

    The camera looks straight at the crater centre (image centre), displaced East of the normal;
    a circle seen at emission e images with axis ratio ~ 1 / cos(e).
    """
    up, north = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])
    east = np.cross(north, up)
    centre = MOON_RADIUS_M * up
    e = math.radians(emission_deg)
    position = centre + distance_m * (math.cos(e) * up + math.sin(e) * east)
    z = (centre - position) / distance_m
    y = np.cross(z, north)
    y /= np.linalg.norm(y)
    R = np.column_stack([np.cross(y, z), y, z])  # x = y cross z: right-handed
    return CraterSet.from_arrays([1], [centre], [radius_m], [radius_m], [0.0]), position, R


GRAZING_CAMERA = Camera.from_fov(128, 128, 60.0)
# Only the filter under test is active (min_b_px, rim fraction and terrain do not reject here).
GRAZING_BASE = dict(min_b_px=0.0, min_rim_fraction_in_image=0.0, check_terrain_occlusion=False)


def test_filter_max_axis_ratio_rejects_a_grazing_view():
    cat, position, R = grazing_view(80.0)  # a / b ~ 1 / cos(80 deg) = 5.76
    default = image_ground_truth(cat, position, R, GRAZING_CAMERA, MaskConfig(**GRAZING_BASE))
    assert MaskConfig().max_axis_ratio == 4.0 and MaskConfig().max_emission_angle_deg == 85.0
    assert default.crater_id.size == 0
    assert default.rejected == {REJECT_RATIO: 1}
    relaxed = image_ground_truth(cat, position, R, GRAZING_CAMERA, MaskConfig(max_axis_ratio=6.0, **GRAZING_BASE))
    assert relaxed.crater_id.tolist() == [1] and REJECT_RATIO not in relaxed.rejected
    ratio = relaxed.ellipses[0, 2] / relaxed.ellipses[0, 3]
    assert 5.5 < ratio < 6.0
    # The threshold itself: just below the imaged ratio rejects, just above accepts.
    for threshold, kept in ((ratio - 0.01, False), (ratio + 0.01, True)):
        truth = image_ground_truth(cat, position, R, GRAZING_CAMERA, MaskConfig(max_axis_ratio=threshold, **GRAZING_BASE))
        assert (truth.crater_id.size == 1) == kept
        assert truth.rejected.get(REJECT_RATIO, 0) == (0 if kept else 1)
    # Seen nearer the normal (40 deg: a / b ~ 1.3) the default keeps it.
    cat, position, R = grazing_view(40.0)
    assert image_ground_truth(cat, position, R, GRAZING_CAMERA, MaskConfig(**GRAZING_BASE)).crater_id.tolist() == [1]


@pytest.mark.parametrize("emission_deg, rejecting, accepting", [(87.0, None, 89.0), (80.0, 79.0, 81.0)])
def test_filter_max_emission_angle_rejects_a_grazing_view(emission_deg, rejecting, accepting):
    cat, position, R = grazing_view(emission_deg)
    loose_ratio = dict(max_axis_ratio=100.0, **GRAZING_BASE)  # a / b is 19 at 87 deg
    strict = MaskConfig(**loose_ratio) if rejecting is None else MaskConfig(max_emission_angle_deg=rejecting, **loose_ratio)
    truth = image_ground_truth(cat, position, R, GRAZING_CAMERA, strict)  # None: the default, 85 deg
    assert truth.crater_id.size == 0
    assert truth.rejected == {REJECT_EMISSION: 1}
    relaxed = image_ground_truth(cat, position, R, GRAZING_CAMERA,
                                 MaskConfig(max_emission_angle_deg=accepting, **loose_ratio))
    assert relaxed.crater_id.tolist() == [1] and relaxed.rejected == {}
    assert relaxed.ellipses[0, 2] / relaxed.ellipses[0, 3] == pytest.approx(1.0 / math.cos(math.radians(emission_deg)),
                                                                             rel=0.03)


class _WallTerrain:
    """A 20 km high ridge 4-6 km along +x from a point; zero elsewhere."""

    def __init__(self, centre_unit: np.ndarray, direction: np.ndarray) -> None:
        self.centre = centre_unit
        self.direction = direction

    def height_at_unit(self, points_unit):
        offset = (points_unit - self.centre) @ self.direction * MOON_RADIUS_M
        return np.where((offset > 4000.0) & (offset < 6000.0), 20000.0, 0.0)


def test_crater_hidden_by_terrain_is_rejected():
    camera = Camera.from_fov(128, 128, 60.0)
    scene = make_scene(3, off_nadir_deg=60.0, n_craters=1, camera=camera, lat_deg=0.0, lon_deg=0.0,
                       heading_deg=90.0, axis_px_range=(8.0, 9.0))
    cat = scene.craters
    config = MaskConfig(min_b_px=0.0, max_axis_ratio=100.0, max_emission_angle_deg=90.0, check_terrain_occlusion=True,
                        occlusion_height_margin_m=25000.0, occlusion_samples=64)
    centre_unit = cat.up[0]
    towards_camera = scene.position_moon - scene.craters.centres_moon[0]
    towards_camera -= (towards_camera @ centre_unit) * centre_unit
    towards_camera /= np.linalg.norm(towards_camera)
    hidden = image_ground_truth(cat, scene.position_moon, scene.R_moon_from_cam, camera, config,
                                terrain=_WallTerrain(centre_unit, towards_camera))
    assert hidden.crater_id.size == 0 and hidden.rejected[REJECT_OCCLUDED] == 1
    behind = image_ground_truth(cat, scene.position_moon, scene.R_moon_from_cam, camera, config,
                                terrain=_WallTerrain(centre_unit, -towards_camera))
    assert behind.crater_id.tolist() == [1]


def _write(tmp_path, scene, poses_R=None, images_dir=None, warn=None):
    R = scene.R_moon_from_cam if poses_R is None else poses_R
    poses = poses_from_table(pose_table_from_arrays([5], scene.position_moon[None], R[None]))
    return write_ground_truth(tmp_path, poses, scene.camera, scene.craters, NO_FILTERS,
                              images_dir=images_dir, progress=False, warn=warn)


def test_coco_masks_decode_to_ellipse_interiors(tmp_path, scene):
    result = _write(tmp_path, scene)
    coco = json.loads((tmp_path / "annotations.json").read_text())
    gt = read_table(tmp_path / "gt_ellipses.parquet").to_pydict()
    assert coco["categories"] == [{"id": 1, "name": "crater", "supercategory": "landform"}]
    assert coco["images"] == [{"id": 5, "file_name": "images/000005.png", "width": 128, "height": 128}]
    assert len(coco["annotations"]) == result.n_annotations == len(gt["crater_id"]) > 20
    checked = 0
    for ann, cid, x, y, a, b, t in zip(coco["annotations"], gt["crater_id"], gt["x_px"], gt["y_px"],
                                       gt["a_px"], gt["b_px"], gt["theta_rad"]):
        assert ann["crater_id"] == cid and ann["image_id"] == 5
        assert ann["ellipse"] == pytest.approx({"x_px": x, "y_px": y, "a_px": a, "b_px": b, "theta_rad": t})
        decoded = mask_utils.decode(ann["segmentation"])
        assert decoded.shape == (128, 128)
        assert ann["area"] == decoded.sum()
        rows, cols = np.nonzero(decoded)
        assert ann["bbox"] == [cols.min(), rows.min(), cols.max() - cols.min() + 1, rows.max() - rows.min() + 1]
        if b < 3.0 or not (a + 1 < x < 127 - a and a + 1 < y < 127 - a):
            continue
        # Direct rasterisation, independent of the conic: pixel centres inside the polygon through
        # 720 points of the parametric ellipse boundary (matplotlib's point-in-polygon test).
        phase = np.linspace(0.0, 2.0 * np.pi, 720, endpoint=False)
        boundary = np.column_stack([x + a * np.cos(phase) * np.cos(t) - b * np.sin(phase) * np.sin(t),
                                    y + a * np.cos(phase) * np.sin(t) + b * np.sin(phase) * np.cos(t)])
        uu, vv = np.meshgrid(np.arange(128.0), np.arange(128.0))
        inside = Path(boundary).contains_points(np.column_stack([uu.ravel(), vv.ravel()]))
        direct = inside.reshape(128, 128)
        iou = np.logical_and(direct, decoded).sum() / np.logical_or(direct, decoded).sum()
        assert iou > 0.95, (cid, iou)
        checked += 1
    assert checked >= 8


def test_rasterize_respects_integer_pixel_centres():
    # Circle of radius 1.2 at (10, 10): the centre pixel and its 4 edge neighbours (centres at
    # distance 1) are inside, a plus sign of 5 pixels; the diagonal ones (distance 1.41) are not.
    mask = rasterize_ellipse(np.array([10.0, 10.0, 1.2, 1.2, 0.0]), 20, 20)
    rows, cols = np.nonzero(mask)
    assert sorted(zip(rows.tolist(), cols.tolist())) == [(9, 10), (10, 9), (10, 10), (10, 11), (11, 10)]


def test_pose_looking_at_the_sky_has_no_annotations(tmp_path, scene):
    # Flip the boresight away from the Moon (rotate 180 deg about the camera x axis).
    R_sky = scene.R_moon_from_cam @ np.diag([1.0, -1.0, -1.0])
    result = _write(tmp_path, scene, poses_R=R_sky)
    coco = json.loads((tmp_path / "annotations.json").read_text())
    assert result.n_images == 1 and coco["annotations"] == []
    assert read_table(tmp_path / "gt_ellipses.parquet").num_rows == 0


def test_missing_or_corrupt_external_images_are_named_and_skipped(tmp_path, scene, capfd):
    images = tmp_path / "images"
    images.mkdir()
    cv2.imwrite(str(images / "000001.png"), np.full((128, 128), 90, np.uint8))
    (images / "000002.png").write_bytes(b"\x89PNG\r\n\x1a\n this is not a PNG body")
    cv2.imwrite(str(images / "000004.png"), np.zeros((64, 64), np.uint8))
    ids = [1, 2, 3, 4]
    poses = poses_from_table(pose_table_from_arrays(ids, np.repeat(scene.position_moon[None], 4, 0),
                                                    np.repeat(scene.R_moon_from_cam[None], 4, 0)))
    messages: list[str] = []
    result = write_ground_truth(tmp_path, poses, scene.camera, scene.craters, NO_FILTERS,
                                images_dir=images, progress=False, warn=messages.append)
    assert sorted(result.skipped_images) == [2, 3, 4]
    assert any("000002.png" in m and "truncated PNG" in m for m in messages)
    assert any("000003.png" in m and "missing" in m for m in messages)
    assert any("000004.png" in m and "64x64" in m for m in messages)
    coco = json.loads((tmp_path / "annotations.json").read_text())
    assert [im["id"] for im in coco["images"]] == [1]
    assert "libpng" not in capfd.readouterr().err  # the damaged PNG never reached libpng
    assert set(read_table(tmp_path / "gt_ellipses.parquet")["image_id"].to_pylist()) == {1}


def test_write_masks_alone_writes_the_masks_manifest(tmp_path, scene):
    # The library call leaves the folder `datagen masks` leaves: ground truth and masks_manifest.json.
    from catalogue_tools.schema import catalogue_table, crater_columns
    from stella.geometry import unit_to_latlon
    from stella.io import atomic_write_json, atomic_write_table, read_json, sha256_file

    craters = scene.craters
    lat, lon = unit_to_latlon(craters.centres_moon)
    rim = np.linalg.norm(craters.centres_moon, axis=1) - MOON_RADIUS_M
    atomic_write_table(tmp_path / "catalogue.parquet", catalogue_table(
        craters.crater_id, crater_columns(lat, lon, craters.a_m, craters.b_m, craters.theta_rad, rim)))
    atomic_write_table(tmp_path / "poses.parquet",
                       pose_table_from_arrays([5], scene.position_moon[None], scene.R_moon_from_cam[None]))
    atomic_write_json(tmp_path / "camera.json", scene.camera.to_dict())
    result = write_masks(tmp_path, tmp_path / "catalogue.parquet", NO_FILTERS, progress=False)
    manifest = read_json(tmp_path / "masks_manifest.json")
    assert result.n_images == 1 and result.n_annotations == len(craters)  # every crater of the scene is seen
    assert manifest["stage"] == "datagen masks"
    assert manifest["counts"] == {"images": 1, "annotations": len(craters), "skipped_images": 0}
    assert manifest["config"]["min_b_px"] == 0.0
    assert manifest["inputs"]["catalogue"]["sha256"] == sha256_file(tmp_path / "catalogue.parquet")
    assert read_table(tmp_path / "gt_ellipses.parquet")["crater_id"].to_pylist() == craters.crater_id.tolist()
