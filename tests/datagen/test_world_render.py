"""The moon world in the renderer: world-fixed background craters, the camera, determinism (docs/world.md)."""

from __future__ import annotations

import numpy as np
import pytest

from catalogue_tools.dem import Terrain
from catalogue_tools.synthetic import build_synthetic_catalogue
from datagen.render import (
    LEGACY_RENDER_FIELDS,
    RenderConfig,
    encode_png,
    image_fingerprint,
    legacy_render_config,
    moon_render_config,
    render_view,
)
from stella.geometry import MOON_RADIUS_M, Camera, local_enu_frame, nominal_attitude, project_points

QUIET = dict(read_noise=0.0, shot_noise=0.0, blur_sigma_px=0.0, exposure_sigma=0.0, gain_sigma=0.0)


@pytest.fixture(scope="module")
def table():
    table, _ = build_synthetic_catalogue(seed=0, min_diameter_km=2.0, region=(-3.0, 3.0, -3.0, 3.0))
    return table


@pytest.fixture(scope="module")
def moon(table):
    return Terrain.from_catalogue(table, world="moon", seed=0)


def _pose(lat_deg: float, lon_deg: float, altitude_m: float, off_nadir_deg: float = 0.0, sun_zenith_deg: float = 50.0):
    up = np.array([np.cos(np.radians(lat_deg)) * np.cos(np.radians(lon_deg)),
                   np.cos(np.radians(lat_deg)) * np.sin(np.radians(lon_deg)), np.sin(np.radians(lat_deg))])
    frame = local_enu_frame(up[None])[0]
    position = (MOON_RADIUS_M + altitude_m) * up
    R = nominal_attitude(position, frame[:, 1], np.radians(off_nadir_deg))
    z = np.radians(sun_zenith_deg)
    sun = np.cos(z) * up + np.sin(z) * frame[:, 0]
    return position, R, sun


def test_overlapping_images_show_the_same_background_craters(moon, table):
    # Image B looks at the ground of image A from another place and angle; reprojecting A's visible
    # points into B must find the same surface. A world drawn with another seed (other background
    # craters, other states of decay) must not match as well.
    camera = Camera.from_fov(160, 160, 40.0)
    config = moon_render_config(**QUIET, albedo_texture=0.0, roughness_slope=0.0, terrain_step_px=1)
    pos_a, R_a, sun = _pose(0.0, 0.0, 8000.0)
    pos_b, R_b, _ = _pose(-0.02, 0.03, 9000.0, off_nadir_deg=12.0)
    R_b = R_b @ np.array([[1, 0, 0], [0, np.cos(0.2), -np.sin(0.2)], [0, np.sin(0.2), np.cos(0.2)]])
    a = render_view(moon, pos_a, R_a, sun, camera, config)
    b = render_view(moon, pos_b, R_b, sun, camera, config)
    other = render_view(Terrain.from_catalogue(table, world="moon", seed=99), pos_b, R_b, sun, camera, config)
    assert a.stats["background_craters"] > 50
    # World points seen by A: the camera ray at the range A's march found.
    vv, uu = np.mgrid[0:camera.height_px, 0:camera.width_px]
    rays = np.stack([(uu - camera.cx_px) / camera.fx_px, (vv - camera.cy_px) / camera.fy_px, np.ones(uu.shape)], -1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    points = pos_a + (rays * a.range_m[..., None]).reshape(-1, 3) @ R_a.T
    px, depth = project_points(points, pos_b, R_b, camera)
    ok = a.hit.ravel() & (depth > 0) & (px[:, 0] > 1) & (px[:, 0] < camera.width_px - 2) & (px[:, 1] > 1) \
        & (px[:, 1] < camera.height_px - 2)
    assert ok.mean() > 0.3
    iu, iv = np.rint(px[ok, 0]).astype(int), np.rint(px[ok, 1]).astype(int)
    seen_a = a.image.ravel()[ok]

    def corr(image: np.ndarray) -> float:
        return float(np.corrcoef(seen_a, image[iv, iu])[0, 1])

    same, different = corr(b.image), corr(other.image)
    assert same > 0.8, same
    assert same > different + 0.2, (same, different)


def test_moon_world_images_are_byte_identical_on_rerun(moon):
    camera = Camera.from_fov(96, 96, 60.0)
    config = moon_render_config(jpeg_quality=85, vignetting=0.2, exposure="auto")
    pos, R, sun = _pose(0.5, -0.5, 30000.0, off_nadir_deg=30.0)
    first = encode_png(render_view(moon, pos, R, sun, camera, config, image_seed=4).image, 8)
    second = encode_png(render_view(moon, pos, R, sun, camera, config, image_seed=4).image, 8)
    assert first == second
    third = encode_png(render_view(moon, pos, R, sun, camera, config, image_seed=5).image, 8)
    assert third != first  # the sensor noise, exposure and gain are drawn per image


def test_exposure_and_gain_vary_per_image_and_vignetting_darkens_corners():
    from datagen.render import apply_sensor

    flat = np.full((64, 64), 0.5, dtype=np.float32)
    config = RenderConfig(exposure_sigma=0.2)
    means = [float(apply_sensor(flat, config, k).mean()) for k in range(8)]
    assert np.std(means) > 0.03  # log-normal sigma 0.2 on 0.5
    vignetted = apply_sensor(flat, RenderConfig(vignetting=0.3), 0)
    assert vignetted[0, 0] == pytest.approx(0.5 * 0.7, abs=1e-3) and vignetted[32, 32] > 0.499
    jpeg = apply_sensor(np.tile(np.linspace(0.2, 0.8, 64, dtype=np.float32), (64, 1)), RenderConfig(jpeg_quality=30), 0)
    assert np.all(np.abs(jpeg * 255 - np.round(jpeg * 255)) < 1e-3)  # decoded 8-bit levels
    assert not np.array_equal(jpeg, apply_sensor(np.tile(np.linspace(0.2, 0.8, 64, dtype=np.float32), (64, 1)),
                                                 RenderConfig(), 0))


def test_camera_and_world_fields_are_in_the_fingerprint_and_legacy_keys_are_unchanged():
    import dataclasses
    import hashlib
    import json

    args = (3, [1.0, 2.0, 3.0], np.eye(3), [0.0, 0.0, 1.0], {"fx_px": 1.0}, )
    legacy = legacy_render_config()
    # The fingerprint of a legacy config is the pre-issue-20 record: no new field in it.
    record = dataclasses.asdict(legacy)
    for name in LEGACY_RENDER_FIELDS:
        del record[name]
    old = {"renderer": 1, "image_id": 3, "position_m": [1.0, 2.0, 3.0], "R_moon_from_cam": list(np.eye(3).ravel()),
           "sun": [0.0, 0.0, 1.0], "camera": {"fx_px": 1.0}, "render": record, "terrain": None}
    assert image_fingerprint(*args, legacy, None) == hashlib.sha256(json.dumps(old, sort_keys=True).encode()).hexdigest()
    keys = {image_fingerprint(*args, dataclasses.replace(legacy, **{name: value}), None)
            for name, value in [("world", "moon"), ("jpeg_quality", 90), ("vignetting", 0.1), ("exposure", "auto"),
                                ("exposure_sigma", 0.1), ("gain_sigma", 0.1), ("albedo_texture", 0.02)]}
    assert len(keys) == 7 and image_fingerprint(*args, legacy, None) not in keys


def test_moon_world_has_fewer_featureless_blocks_than_legacy(table):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
    from bench_realism import featureless_fraction

    # 113 m/px, as a 1024 px orbit image from 100 km (issue 20: ~20 % featureless blocks there).
    camera = Camera.from_fov(256, 256, 60.0)
    pos, R, sun = _pose(1.0, 1.0, 25000.0, off_nadir_deg=40.0, sun_zenith_deg=57.0)
    sensor = dict(read_noise=0.003, shot_noise=0.008, blur_sigma_px=0.6)
    legacy = render_view(Terrain.from_catalogue(table), pos, R, sun, camera, legacy_render_config(**sensor))
    new = render_view(Terrain.from_catalogue(table, world="moon", seed=0), pos, R, sun, camera,
                      moon_render_config(**sensor))
    before, after = featureless_fraction(legacy.image), featureless_fraction(new.image)
    assert before > 0.05  # measured 0.13
    assert after < 0.5 * before  # measured 0.04


def test_the_rendered_surface_is_the_terrain_with_its_highland_relief(table):
    # The ray-marched surface of the moon world lies on Terrain.height_at_unit, relief included: the
    # labels and the catalogue's rim heights are taken on the same heights (background craters and
    # pixel-scale roughness, which height_at_unit leaves out, are switched off here).
    from catalogue_tools.relief import HighlandRelief

    terrain = Terrain.from_catalogue(table, world="moon", seed=0, highland=HighlandRelief(seed=0))
    terrain.background = None
    camera = Camera.from_fov(160, 160, 40.0)
    config = moon_render_config(**QUIET, roughness_slope=0.0, terrain_step_px=1)
    pos, R, sun = _pose(0.3, 0.2, 40000.0, off_nadir_deg=20.0, sun_zenith_deg=60.0)
    result = render_view(terrain, pos, R, sun, camera, config)
    vv, uu = np.mgrid[0:camera.height_px, 0:camera.width_px]
    rays = np.stack([(uu - camera.cx_px) / camera.fx_px, (vv - camera.cy_px) / camera.fy_px, np.ones(uu.shape)], -1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    points = (pos + (rays * result.range_m[..., None]).reshape(-1, 3) @ R.T)[result.hit.ravel()]
    radius = np.linalg.norm(points, axis=1)
    up = points / radius[:, None]
    error = radius - MOON_RADIUS_M - terrain.height_at_unit(up)
    relief = terrain.highland.height_at_unit(up, terrain.albedo_at_unit(up))
    assert float(np.std(relief)) > 50.0  # the view holds hundreds of metres of it (measured: rms 129 m)
    # Measured: 0.3 m median, 1.8 m at 95 % (against 175 / 409 m from the heights without the relief).
    assert float(np.median(np.abs(error))) < 3.0, np.median(np.abs(error))
    assert float(np.percentile(np.abs(error), 95)) < 10.0
    # Without the relief the same view is another image.
    terrain.highland = None
    plain = render_view(terrain, pos, R, sun, camera, config)
    assert float(np.mean(np.abs(plain.image - result.image))) > 0.01
