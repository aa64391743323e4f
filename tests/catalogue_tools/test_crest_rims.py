"""Crest rims: the moon world's crater sizes as the rim crests degraded craters show (docs/world.md, "Rim crests")."""

from __future__ import annotations

import json

import numpy as np
import pytest

from catalogue_tools import morphology
from catalogue_tools.build import SyntheticWorldConfig, synthetic_catalogue_path
from catalogue_tools.dem import CraterRelief, Terrain, crater_depth_m
from catalogue_tools.schema import load_catalogue
from datagen.terrain_sampling import load_terrain
from stella.errors import InputError
from stella.geometry import MOON_RADIUS_M, latlon_to_unit

REGION = (-4.0, 4.0, 10.0, 18.0)


def _east_profile(relief: CraterRelief, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Heights along the equator east of a crater at (0, 0), and the distances in units of ``radius_m``."""
    x = np.linspace(0.0, 2.2 * radius_m, 2201)
    lon = np.degrees(x / MOON_RADIUS_M)
    heights = relief.height_at_unit(latlon_to_unit(np.zeros_like(lon), lon).reshape(-1, 3))
    return x / radius_m, heights


def test_diffusion_moves_the_crest_outwards():
    table = morphology.crest_radius_table()
    assert table.shape == (1 + len(morphology.COMPLEX_TABLE_KM), morphology.N_S)
    simple = table[0]
    assert 1.0 <= simple[0] < 1.03  # fresh: on the rim
    assert np.all(np.diff(simple) >= 0) and simple[-1] > 1.5  # the most degraded: beyond 1.5 fresh radii
    # The median crater (u = 0.71) has its crest about 1.35-1.4 fresh radii out.
    assert 1.3 < float(morphology.crest_factor(np.array([0]), morphology.s_index(np.array([0.71])))[0]) < 1.45


@pytest.mark.parametrize("u", [0.0, 0.4, 0.71, 1.0])
def test_crest_rims_put_the_highest_point_on_the_catalogue_rim(u):
    radius = 500.0
    args = (np.array([0.0]), np.array([0.0]), np.array([radius]), np.array([radius]), np.array([0.0]))
    rho, crest = _east_profile(CraterRelief(*args, degradation=np.array([u]), crest_rims=True), radius)
    assert abs(float(rho[np.argmax(crest)]) - 1.0) < 0.01
    rho, fresh = _east_profile(CraterRelief(*args, degradation=np.array([u])), radius)
    expected = float(morphology.crest_factor(np.array([0]), morphology.s_index(np.array([u])))[0])
    assert abs(float(rho[np.argmax(fresh)]) - expected) < 0.01
    # A crest-rim crater is the smaller fresh crater whose crest lies there: shallower by about that factor.
    assert float(-crest.min()) == pytest.approx(float(-fresh.min()) / expected, rel=0.05)


def test_crest_rim_shapes_are_the_fresh_craters_inside_them():
    a, b = np.array([300.0, 4000.0]), np.array([250.0, 3600.0])
    u = np.array([0.2, 0.9])
    shapes = morphology.CraterShapes.build(np.zeros(2), np.zeros(2), a, b, np.zeros(2), degradation=u, crest_rims=True)
    c = morphology.crest_factor(morphology.morph_class((a + b) / 1000.0), morphology.s_index(u))
    assert np.allclose(shapes.crest_rho, c) and np.all(c > 1.0)
    assert np.allclose(shapes.inv_a, c / a) and np.allclose(shapes.inv_b, c / b)
    assert np.allclose(shapes.depth_m, crater_depth_m((a + b) / c))
    # The rim height the labels take is the relief on the crest, not on the fresh rim inside it.
    on_crest = morphology.rim_crest_m(shapes.depth_m, shapes.rim_height_m, shapes.peak_m, shapes.morph, shapes.s_idx,
                                      shapes.fill_m, rho=shapes.crest_rho)
    on_fresh = morphology.rim_crest_m(shapes.depth_m, shapes.rim_height_m, shapes.peak_m, shapes.morph, shapes.s_idx,
                                      shapes.fill_m)
    assert np.all(on_crest > on_fresh)
    assert morphology.CraterShapes.build(np.zeros(2), np.zeros(2), a, b, np.zeros(2), degradation=u).crest_rho is None


@pytest.fixture(scope="module")
def crest_catalogue():
    fresh = SyntheticWorldConfig(seed=0, min_diameter_km=4.0, region_deg=REGION)
    crest = SyntheticWorldConfig(seed=0, min_diameter_km=4.0, region_deg=REGION, crest_rims=True)
    return (synthetic_catalogue_path(fresh, progress=False, world="moon"),
            synthetic_catalogue_path(crest, progress=False, world="moon"))


def test_crest_rims_world_is_a_catalogue_of_its_own(crest_catalogue):
    fresh_path, crest_path = crest_catalogue
    assert fresh_path != crest_path
    meta = json.loads(crest_path.with_name(crest_path.stem + ".meta.json").read_text())
    assert meta["crest_rims"] is True and meta["key"]["crest_rims"] is True
    fresh, crest = load_catalogue(fresh_path), load_catalogue(crest_path)
    assert np.array_equal(fresh["a_m"].to_numpy(), crest["a_m"].to_numpy())  # the same craters, listed alike
    # Rims measured on the crests of the crest world sit higher than on the fresh world's rims, inside its crests.
    assert float(np.median(crest["rim_height_m"].to_numpy() - fresh["rim_height_m"].to_numpy())) > 0.0
    assert load_terrain(str(crest_path), world="moon").crest_rims is True
    assert load_terrain(str(fresh_path), world="moon").crest_rims is False
    assert load_terrain(str(crest_path), world="legacy").relief.moon is False  # no effect on the legacy world


def test_a_bad_crest_rims_field_is_one_clear_error(crest_catalogue, tmp_path):
    _, crest_path = crest_catalogue
    path = tmp_path / "catalogue.parquet"
    path.write_bytes(crest_path.read_bytes())
    meta = json.loads(crest_path.with_name(crest_path.stem + ".meta.json").read_text())
    (tmp_path / "catalogue.meta.json").write_text(json.dumps({**meta, "crest_rims": "yes"}))
    with pytest.raises(InputError, match="field 'crest_rims', value 'yes'"):
        Terrain.from_catalogue(path, world="moon")


def test_background_labels_of_a_crest_world_stand_on_the_crest_relief_the_renderer_draws(monkeypatch):
    # Labels of craters inside bigger background craters take their height on those craters' relief: in a crest
    # world that relief is the crest-rim one (the renderer's Terrain.background_shapes), not the fresh-rim one.
    import catalogue_tools.dem as dem
    import datagen.masks as masks
    from catalogue_tools.synthetic import BackgroundPopulation
    from stella.geometry import Camera

    built = []

    class Recording(CraterRelief):
        def __init__(self, *args, **kwargs):
            built.append(kwargs.get("crest_rims", False))
            super().__init__(*args, **kwargs)

    monkeypatch.setattr(dem, "CraterRelief", Recording)
    camera = Camera.from_fov(256, 256, 30.0)
    position = np.array([MOON_RADIUS_M + 60000.0, 0.0, 0.0])
    R = np.column_stack([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]])  # nadir: boresight -x
    heights = {}
    for crest in (False, True):
        world = Terrain(world="moon", background=BackgroundPopulation(0, 20000.0), crest_rims=crest)
        craters = masks.background_crater_set(world, position, R, camera, masks.MaskConfig())
        heights[crest] = np.linalg.norm(craters.centres_moon, axis=1) - MOON_RADIUS_M
        assert built and set(built) == {crest}  # nested craters were found, on the relief of this world
        built.clear()
    assert heights[True].shape == heights[False].shape and not np.allclose(heights[True], heights[False])


def test_crest_rims_need_the_highland_relief():
    from catalogue_tools.build import SyntheticWorldConfig
    from stella.errors import ConfigError

    with pytest.raises(ConfigError, match="field 'catalogue.synthetic.crest_rims'"):
        SyntheticWorldConfig(crest_rims=True, highland_relief=False).validate()
