"""The moon world's highland relief: world-fixed, smooth, bounded, in every height the terrain gives,
and under the rim heights of the moon world's catalogue (issue 20)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from catalogue_tools.build import SyntheticWorldConfig, synthetic_catalogue_path
from catalogue_tools.relief import HighlandRelief, smooth_value_noise
from catalogue_tools.rim import rim_heights_m, rim_sample_points
from catalogue_tools.schema import load_catalogue
from datagen.terrain_sampling import load_terrain
from stella.geometry import MOON_RADIUS_M, latlon_to_unit

pytestmark = pytest.mark.usefixtures("isolated_stella_cache")

REGION = (-4.0, 4.0, -4.0, 4.0)


def _points(n: int, seed: int = 0, span_deg: float = 3.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return latlon_to_unit(rng.uniform(-span_deg, span_deg, n), rng.uniform(-span_deg, span_deg, n)).reshape(-1, 3)


def test_relief_is_world_fixed_bounded_and_varies_at_its_wavelengths():
    relief = HighlandRelief(seed=3)
    pts = _points(4000)
    h = relief.raw_at_unit(pts)
    # The same points in another order and another call: the same heights (nothing per image).
    order = np.random.default_rng(1).permutation(len(pts))
    assert np.array_equal(HighlandRelief(seed=3).raw_at_unit(pts[order]), h[order])
    assert np.all(np.abs(h) <= relief.max_height_m + 1e-9)
    assert relief.max_height_m == pytest.approx(0.5 * 0.06 * (2000 + 4000 + 8000 + 16000 + 32000 + 64000))
    # Hundreds of metres of relief, not a constant: rms over a few degrees of highland.
    assert 100.0 < float(np.std(h)) < relief.max_height_m
    # Another seed is another relief.
    assert np.corrcoef(h, HighlandRelief(seed=4).raw_at_unit(pts))[0, 1] < 0.5


def test_smooth_noise_has_continuous_slopes_across_lattice_cells():
    # A line across many cells of a 1 km lattice, sampled every 5 m: the second difference stays
    # small everywhere (a trilinear lattice would kink at every cell face).
    x = np.arange(0.0, 20000.0, 5.0)
    line = np.column_stack([x, np.full_like(x, 333.0), np.full_like(x, 777.0)])
    n = smooth_value_noise(line, 1000.0, seed=1)
    assert np.all(np.abs(n) <= 1.0)
    second = np.abs(np.diff(n, 2))
    # Quintic fades: |n''| <= ~6 * (max lattice step 2) / wavelength^2 * 5 m^2 = 3e-4 per sample pair.
    assert float(second.max()) < 4e-4
    first = np.abs(np.diff(n))
    assert float(first.max()) > 1e-3  # it does vary


def test_maria_get_the_mare_share_of_the_relief():
    relief = HighlandRelief(seed=0, mare=0.2)
    assert relief.weight(1.0) == pytest.approx(1.0)
    assert relief.weight(0.6) == pytest.approx(0.2)
    assert relief.weight(0.8) == pytest.approx(0.6)
    pts = _points(10)
    assert np.allclose(relief.height_at_unit(pts, 0.6), 0.2 * relief.raw_at_unit(pts))


def test_from_dict_round_trip_and_bad_fields():
    relief = HighlandRelief(seed=2, slope=0.05)
    assert HighlandRelief.from_dict(json.loads(json.dumps(relief.to_dict()))) == relief
    with pytest.raises(ValueError, match="unknown field 'amplitude'"):
        HighlandRelief.from_dict({"amplitude": 3})
    with pytest.raises(ValueError, match="field 'slope'"):
        HighlandRelief(slope=-1)


@pytest.fixture(scope="module")
def catalogues():
    config = SyntheticWorldConfig(seed=0, min_diameter_km=4.0, region_deg=REGION)
    return {world: synthetic_catalogue_path(config, progress=False, world=world) for world in ("legacy", "moon")}


def test_moon_catalogue_rims_sit_on_the_moon_terrain(catalogues):
    legacy, moon = load_catalogue(catalogues["legacy"]), load_catalogue(catalogues["moon"])
    assert catalogues["legacy"] != catalogues["moon"]
    # The same craters ...
    for name in ("crater_id", "lat_deg", "lon_deg", "a_m", "b_m", "theta_rad"):
        assert np.array_equal(legacy[name].to_numpy(), moon[name].to_numpy())
    meta = json.loads(catalogues["moon"].with_name(catalogues["moon"].stem + ".meta.json").read_text())
    assert meta["world"] == "moon" and HighlandRelief.from_dict(meta["highland_relief"]) == HighlandRelief(seed=0)
    # ... with rim heights that are the medians of the moon terrain (relief included) on their rims.
    terrain = load_terrain(str(catalogues["moon"]), world="moon")
    assert terrain.highland == HighlandRelief(seed=0)
    cols = {name: moon[name].to_numpy() for name in ("lat_deg", "lon_deg", "a_m", "b_m", "theta_rad")}
    expected = rim_heights_m(cols["lat_deg"], cols["lon_deg"], cols["a_m"], cols["b_m"], cols["theta_rad"], terrain,
                             progress=False)
    assert np.allclose(moon["rim_height_m"].to_numpy(), expected, atol=1e-6)
    radius = np.linalg.norm(np.column_stack([moon[c].to_numpy() for c in ("x_m", "y_m", "z_m")]), axis=1)
    assert np.allclose(radius, MOON_RADIUS_M + expected, atol=1e-3)
    # The relief moved them by hundreds of metres against the legacy world's.
    shift = moon["rim_height_m"].to_numpy() - legacy["rim_height_m"].to_numpy()
    assert float(np.std(shift)) > 100.0


def test_every_height_of_the_moon_terrain_holds_the_relief(catalogues):
    moon = load_terrain(str(catalogues["moon"]), world="moon")
    plain = load_terrain(str(catalogues["legacy"]), world="moon")  # the same world without the relief
    assert plain.highland is None
    pts = _points(300, seed=5)
    relief = moon.highland.height_at_unit(pts, moon.albedo_at_unit(pts))
    assert np.allclose(moon.height_at_unit(pts) - plain.height_at_unit(pts), relief)
    assert np.allclose(moon.surface_at_unit(pts)[0] - plain.surface_at_unit(pts)[0], relief)
    from stella.geometry import unit_to_latlon

    lat, lon = unit_to_latlon(pts)
    assert np.allclose(moon.height_m(lat, lon), moon.height_at_unit(pts))
    a = np.full(30, 8000.0)
    centres, rims = rim_sample_points(lat[:30], lon[:30], a, 0.7 * a, np.zeros(30), 16)
    assert np.allclose(moon.heights_at_rims(centres, a, rims), moon.height_at_unit(rims))


def test_highland_octaves_choose_the_relief_and_its_catalogue(catalogues):
    # The default relief has 6 octaves (2-64 km); 4 octaves is the world cda_cpu_moon.pt was trained on,
    # a catalogue of its own (its own key and rim heights), with the 4-octave relief recorded in its meta.
    assert HighlandRelief().octaves == 6 and SyntheticWorldConfig().highland_octaves == 6
    four = SyntheticWorldConfig(seed=0, min_diameter_km=4.0, region_deg=REGION, highland_octaves=4)
    path = synthetic_catalogue_path(four, progress=False, world="moon")
    assert path not in (catalogues["moon"], catalogues["legacy"])
    assert load_terrain(str(path), world="moon").highland == HighlandRelief(seed=0, octaves=4)
    shallow, deep = load_catalogue(path)["rim_height_m"].to_numpy(), load_catalogue(catalogues["moon"])["rim_height_m"].to_numpy()
    assert float(np.std(deep - shallow)) > 100.0  # the 32 and 64 km octaves move rims by hundreds of metres
    # The field itself: 6 octaves are the 4 plus two longer ones, bounded by their amplitudes and long-waved:
    # points 200 m apart differ by far less in the added part than points degrees apart.
    pts = _points(2000, seed=2)
    added = HighlandRelief(seed=0).raw_at_unit(pts) - HighlandRelief(seed=0, octaves=4).raw_at_unit(pts)
    assert np.all(np.abs(added) <= 0.5 * 0.06 * (32000 + 64000) + 1e-9) and float(np.std(added)) > 200.0
    lat, lon = np.radians(0.5), np.radians(0.5)
    near = latlon_to_unit(np.degrees([lat, lat]), np.degrees([lon, lon + 200.0 / MOON_RADIUS_M])).reshape(-1, 3)
    step = np.diff(HighlandRelief(seed=0).raw_at_unit(near) - HighlandRelief(seed=0, octaves=4).raw_at_unit(near))
    assert abs(float(step[0])) < 0.05 * float(np.std(added))


def test_highland_relief_false_is_the_world_before_it(catalogues):
    config = SyntheticWorldConfig(seed=0, min_diameter_km=4.0, region_deg=REGION, highland_relief=False)
    assert synthetic_catalogue_path(config, progress=False, world="moon") == catalogues["legacy"]
    assert load_terrain(str(catalogues["legacy"]), world="moon").highland is None


def test_moon_labels_are_tested_for_occlusion_on_the_moon_terrain(catalogues):
    # The moon catalogue's rims sit on the relief; tested against the legacy heights, the ones in its
    # valleys would count as buried (a quarter of them in the first rendered week, before the fix).
    from datagen.masks import MaskConfig, image_ground_truth, occlusion_terrain, read_catalogue_craters
    from datagen.random_poses import RandomPoseConfig, sample_random_poses
    from stella.geometry import Camera
    from stella.io.readers import poses_from_table

    config = MaskConfig(world="moon")
    terrain = occlusion_terrain(config, catalogues["moon"])
    assert terrain.highland == HighlandRelief(seed=0)
    assert occlusion_terrain(MaskConfig(world="moon", check_terrain_occlusion=False), catalogues["moon"]) is None
    assert occlusion_terrain(MaskConfig(), catalogues["legacy"]).highland is None
    craters, _ = read_catalogue_craters(catalogues["moon"])
    poses = poses_from_table(sample_random_poses(RandomPoseConfig(region_deg=(-2, 2, -2, 2), off_nadir_deg=(40.0,)), 3,
                                                 np.random.default_rng(4)), source="poses")
    camera = Camera.from_fov(512, 512, 60.0)
    legacy_heights = load_terrain(str(catalogues["moon"]))
    kept, open_sky, buried = 0, 0, 0
    for i in range(len(poses)):
        r, R = poses.position_moon[i], poses.R_moon_from_cam[i]
        kept += int(image_ground_truth(craters, r, R, camera, config, terrain, world=terrain).in_catalogue.sum())
        open_sky += int(image_ground_truth(craters, r, R, camera, MaskConfig(world="moon", check_terrain_occlusion=False),
                                           None, world=terrain).in_catalogue.sum())
        buried += int(image_ground_truth(craters, r, R, camera, config, legacy_heights, world=terrain).in_catalogue.sum())
    assert open_sky > 30  # measured: kept 50, open sky 50, on the legacy heights 32
    assert kept >= 0.95 * open_sky, (kept, open_sky)
    assert buried < 0.9 * open_sky, (buried, open_sky)  # what the wrong heights would do
