"""The visibility query never misses a crater that some pose within the uncertainty sees.

Brute force: project the whole (regional) catalogue with :func:`stella.geometry.project_craters`
from many poses sampled in the uncertainty set (all 8 corners of the position box, face
centres, random interior points, each combined with attitude errors of the full angle about
the camera axes and random axes) and check that every crater seen is in the query result.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from catalogue_tools.index import CatalogueIndex
from catalogue_tools.schema import crater_set
from catalogue_tools.synthetic import build_synthetic_catalogue
from stella.geometry import (
    MOON_RADIUS_M,
    Camera,
    axis_angle_to_matrix,
    ellipses_in_image,
    latlon_to_unit,
    nominal_attitude,
    project_craters,
    project_points,
    rim_points_moon,
)


@pytest.fixture(scope="module")
def regional():
    # Synthetic craters of D >= 1 km around (lat 20, lon 30), with rim heights of +/- 3 km so that
    # the centres do not all sit on one sphere.
    table, _ = build_synthetic_catalogue(seed=11, min_diameter_km=1.0, region=(8.0, 32.0, 16.0, 44.0))
    rng = np.random.default_rng(5)
    from catalogue_tools.schema import with_rim_heights

    table = with_rim_heights(table, rng.uniform(-3000.0, 3000.0, table.num_rows))
    return table, CatalogueIndex(table)


def sampled_poses(position, R, sigma_pos_m, sigma_att_deg, rng, n_random=12):
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
    faces = np.vstack([np.eye(3), -np.eye(3)])
    offsets = np.vstack([np.zeros((1, 3)), corners, faces, rng.uniform(-1, 1, (n_random, 3))]) * sigma_pos_m
    angle = math.radians(sigma_att_deg)
    axes = np.vstack([np.eye(3)[:2], -np.eye(3)[:2], rng.normal(size=(2, 3))])
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    attitudes = [R] + [R @ axis_angle_to_matrix(angle * axis) for axis in axes]
    for offset in offsets:
        for attitude in attitudes:
            yield position + offset, attitude


def seen_by_pose(arrays, position, R, camera, min_axis_px):
    """Craters whose ellipse is valid, reaches the image (centre inside, or a rim point inside) and is big enough."""
    # Speed only: a crater with a rim point (or its ellipse centre, inside the rim's image) in the
    # image has its centre direction within half_diagonal + asin(a / range) of the boresight.
    line = arrays.centres_moon - position
    distance = np.linalg.norm(line, axis=1)
    off_axis = np.arccos(np.clip((line @ R[:, 2]) / distance, -1.0, 1.0))
    reach = camera.half_diagonal_fov_rad + 0.01 + np.arcsin(np.minimum(1.0, arrays.a_m / distance))
    near = np.flatnonzero(off_axis <= reach)
    found = _seen_subset(arrays, near, position, R, camera, min_axis_px)
    return near[found]


def _seen_subset(arrays, rows, position, R, camera, min_axis_px):
    proj = project_craters(arrays.centres_moon[rows], arrays.a_m[rows], arrays.b_m[rows], arrays.theta_rad[rows],
                           position, R, camera)
    big = proj.visible & (np.nan_to_num(proj.ellipses[:, 2]) >= min_axis_px)
    centre_in = big & ellipses_in_image(proj.ellipses, camera)
    candidates = np.flatnonzero(big & ~centre_in)
    rim_in = np.zeros_like(big)
    if candidates.size:
        sel = rows[candidates]
        rims = rim_points_moon(arrays.centres_moon[sel], arrays.a_m[sel], arrays.b_m[sel], arrays.theta_rad[sel],
                               n_points=24)
        pixels, depth = project_points(rims.reshape(-1, 3), position, R, camera)
        inside = ((depth > 0) & (pixels[:, 0] >= -0.5) & (pixels[:, 0] <= camera.width_px - 0.5)
                  & (pixels[:, 1] >= -0.5) & (pixels[:, 1] <= camera.height_px - 0.5))
        rim_in[candidates] = inside.reshape(candidates.size, -1).any(axis=1)
    return np.flatnonzero(centre_in | rim_in)


@pytest.mark.parametrize("altitude_km, off_nadir_deg, fov_deg, sigma_pos_m, sigma_att_deg, min_axis_px", [
    (100.0, 40.0, 60.0, 11000.0, 0.02, 3.0),     # the paper's mission: 100 km, 40 deg forward-looking
    (100.0, 0.0, 30.0, 11000.0, 0.02, 2.0),      # nadir, narrow camera
    (60.0, 65.0, 45.0, 11000.0, 1.0, 3.0),       # low, grazing view, large attitude error
    (150.0, 20.0, 20.0, 25000.0, 0.5, 1.0),      # big position box, small threshold
])
def test_query_never_misses_a_crater_seen_from_the_uncertainty_set(regional, altitude_km, off_nadir_deg, fov_deg,
                                                                   sigma_pos_m, sigma_att_deg, min_axis_px):
    table, index = regional
    arrays = crater_set(table)
    camera = Camera.from_fov(512, 384, fov_deg)
    rng = np.random.default_rng(int(altitude_km + off_nadir_deg))
    total_seen, total_query = 0, 0
    for trial in range(3):
        up = latlon_to_unit(rng.uniform(14.0, 26.0), rng.uniform(22.0, 38.0))
        heading = rng.uniform(0, 2 * np.pi)
        east = np.cross([0.0, 0.0, 1.0], up)
        east /= np.linalg.norm(east)
        along = math.cos(heading) * np.cross(up, east) + math.sin(heading) * east
        position = (MOON_RADIUS_M + altitude_km * 1000.0) * up
        R = nominal_attitude(position, along, math.radians(off_nadir_deg))
        query = index.visible_subcatalogue(position, R, camera, sigma_pos_m=sigma_pos_m,
                                           sigma_att_deg=sigma_att_deg, min_axis_px=min_axis_px)
        assert np.all(np.diff(query) > 0)
        union = set()
        for pose_position, pose_R in sampled_poses(position, R, sigma_pos_m, sigma_att_deg, rng):
            union.update(seen_by_pose(arrays, pose_position, pose_R, camera, min_axis_px).tolist())
        missed = union - set(query.tolist())
        assert not missed, f"query missed {len(missed)} of {len(union)} craters seen (e.g. row {min(missed)})"
        total_seen += len(union)
        total_query += query.size
    # The region holds many craters near the view, so this is not vacuous, and the query prunes:
    # it is far smaller than the catalogue and not absurdly larger than what is seen.
    assert total_seen > 30
    assert total_query < 0.5 * 3 * table.num_rows
    assert total_query < 8 * total_seen


@pytest.mark.parametrize("region, lat_deg, lon_deg", [
    ((-90.0, -70.0, -180.0, 180.0), -88.5, 123.0),     # over the south pole: the cap holds the pole
    ((-12.0, 12.0, 165.0, -165.0), 1.0, 179.7),        # across the 180 deg meridian
])
def test_query_never_misses_at_the_pole_and_the_antimeridian(region, lat_deg, lon_deg):
    table, _ = build_synthetic_catalogue(seed=2, min_diameter_km=2.0, region=region)
    index = CatalogueIndex(table)
    arrays = crater_set(table)
    camera = Camera.from_fov(512, 512, 50.0)
    rng = np.random.default_rng(3)
    up = latlon_to_unit(lat_deg, lon_deg)
    for heading in (0.0, 1.3, 2.9, 4.4):
        reference = np.array([1.0, 0.0, 0.0]) if abs(lat_deg) > 80 else np.array([0.0, 0.0, 1.0])
        east = np.cross(reference, up)
        east /= np.linalg.norm(east)
        along = math.cos(heading) * np.cross(up, east) + math.sin(heading) * east
        position = (MOON_RADIUS_M + 100e3) * up
        R = nominal_attitude(position, along, math.radians(35.0))
        query = set(index.visible_subcatalogue(position, R, camera, min_axis_px=2.0).tolist())
        union = set()
        for pose_position, pose_R in sampled_poses(position, R, 11000.0, 0.02, rng, n_random=4):
            union.update(seen_by_pose(arrays, pose_position, pose_R, camera, 2.0).tolist())
        assert len(union) > 20
        assert not union - query


def test_query_drops_craters_too_small_or_out_of_view(regional):
    table, index = regional
    arrays = crater_set(table)
    camera = Camera.from_fov(512, 512, 30.0)
    position = (MOON_RADIUS_M + 100e3) * latlon_to_unit(20.0, 30.0)
    east = np.cross([0.0, 0.0, 1.0], position)
    R = nominal_attitude(position, east / np.linalg.norm(east), 0.0)
    everything = index.visible_subcatalogue(position, R, camera, min_axis_px=0.0)
    large = index.visible_subcatalogue(position, R, camera, min_axis_px=20.0)
    # f = 955 px; from >= ~85 km a 20 px semi-major axis needs a_m >~ 1.7 km: the threshold bites.
    assert set(large.tolist()) < set(everything.tolist())
    assert np.all(arrays.a_m[large] > 1000.0)
    # A crater whose rim stays 4 deg (120 km) away from the sub-camera point is never returned
    # (the 30 deg nadir footprint plus the 11 km box reach ~1.3 deg); large basins reach by their rims.
    distance = np.degrees(np.arccos(np.clip(latlon_to_unit(table["lat_deg"].to_numpy(), table["lon_deg"].to_numpy())
                                            @ (position / np.linalg.norm(position)), -1, 1)))
    rim_distance = distance - np.degrees(arrays.a_m / MOON_RADIUS_M)
    assert np.all(rim_distance[everything] < 4.0)
    assert np.sum(distance > 10.0) > 100


def test_query_on_empty_and_far_side(regional):
    table, index = regional
    camera = Camera.from_fov(256, 256, 40.0)
    # A camera over the far side of the Moon sees none of the region (lat 8-32, lon 16-44).
    position = (MOON_RADIUS_M + 100e3) * latlon_to_unit(-20.0, -150.0)
    east = np.cross([0.0, 0.0, 1.0], position)
    R = nominal_attitude(position, east / np.linalg.norm(east), math.radians(30.0))
    assert index.visible_subcatalogue(position, R, camera).size == 0
