"""MAP PnC (issue 14): the prior as weighted evidence, the per-image noise scale, the pose covariance,
the covariance columns of estimates.parquet and the covariance-weighted OD."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_od_core import MU, cresent_track

from stella.geometry import angular_error_rad, axis_angle_to_matrix, make_scene
from stella.locate import estimates_table
from stella.od import ODConfig, determine_orbit
from stella.od.api import fix_scales
from stella.pose import PoseConfig, ellipse_residuals, estimate_pose, project_matched
from stella.simulate import DetectionNoise, draw_prior, simulate_detections
from stella.types import PosePrior, failed_estimate


def scene_and_craters(seed: int, n: int = 40, off_nadir: float = 40.0):
    scene = make_scene(seed, off_nadir_deg=off_nadir, n_craters=n)
    craters = scene.craters
    return scene, craters


def noisy(scene, noise_px: float, seed: int) -> np.ndarray:
    """The scene's ellipses with Gaussian noise (no misses, no spurious: rows stay matched)."""
    det, _, source = simulate_detections(scene.ellipses, scene.camera, DetectionNoise(noise_px, 0.0, 0.0),
                                         np.random.default_rng(seed))
    order = np.argsort(source)
    return det[order]


def unit_parameters(est, prior: PosePrior) -> np.ndarray:
    """The estimate in the solver's unit-box parameters (rotation vector / delta, offset / gamma)."""
    omega = Rotation.from_matrix(prior.R_moon_from_cam.T @ est.R_moon_from_cam).as_rotvec()
    return np.concatenate([omega / np.radians(prior.sigma_att_deg),
                           (est.position_moon - prior.position_moon) / prior.sigma_pos_m])


def test_prior_attitude_at_truth_and_noise_free_ellipses_give_the_exact_pose():
    scene, craters = scene_and_craters(3)
    rng = np.random.default_rng(3)
    prior = PosePrior(scene.position_moon + rng.uniform(-11e3, 11e3, 3), scene.R_moon_from_cam, 11e3, 0.02)
    est = estimate_pose(scene.ellipses, craters, prior, scene.camera)
    assert est.ok
    assert np.linalg.norm(est.position_moon - scene.position_moon) < 1e-6
    assert angular_error_rad(est.R_moon_from_cam, scene.R_moon_from_cam) < 1e-10
    assert est.sigma_px < 1e-5          # noise-free: the estimated noise is (almost) nothing
    assert est.sigma_pos_m < 1e-3


@pytest.mark.parametrize("seed", [0, 1])
def test_noise_free_scene_is_exact_even_with_the_prior_attitude_off(seed):
    # The prior pulls only as hard as the image residuals allow: none here.
    scene, craters = scene_and_craters(seed, n=30, off_nadir=55.0)
    prior = draw_prior(scene.position_moon, scene.R_moon_from_cam, 11e3, 0.02, np.random.default_rng(seed))
    est = estimate_pose(scene.ellipses, craters, prior, scene.camera)
    assert np.linalg.norm(est.position_moon - scene.position_moon) < 1e-6
    assert angular_error_rad(est.R_moon_from_cam, scene.R_moon_from_cam) < 1e-9


def test_very_loose_prior_equals_the_unweighted_box_fit():
    scene, craters = scene_and_craters(5)
    prior = draw_prior(scene.position_moon, scene.R_moon_from_cam, 11e3, 0.02, np.random.default_rng(5))
    det = noisy(scene, 1.0, 5)
    box = estimate_pose(det, craters, prior, scene.camera, config=PoseConfig(prior="box"))
    loose = estimate_pose(det, craters, prior, scene.camera,
                          config=PoseConfig(prior_att_sigma_factor=1e6, prior_pos_sigma_factor=1e6))
    default = estimate_pose(det, craters, prior, scene.camera)
    assert np.linalg.norm(loose.position_moon - box.position_moon) < 1e-4
    assert angular_error_rad(loose.R_moon_from_cam, box.R_moon_from_cam) < 1e-8
    # ... and the default weight does move the pose (so the comparison above can fail).
    assert np.linalg.norm(default.position_moon - box.position_moon) > 0.1


def test_very_tight_prior_holds_the_attitude_at_the_prior():
    scene, craters = scene_and_craters(6, n=25)
    prior = draw_prior(scene.position_moon, scene.R_moon_from_cam, 11e3, 0.02, np.random.default_rng(6))
    det = noisy(scene, 1.0, 6)
    # A fixed noise scale: the estimated one differs by its degrees-of-freedom correction (6 free
    # parameters against 3), which would change the weight of the position prior a little.
    tight = estimate_pose(det, craters, prior, scene.camera,
                          config=PoseConfig(prior_att_sigma_factor=1e-6, sigma_px=0.8))
    box = estimate_pose(det, craters, prior, scene.camera, config=PoseConfig(prior="box"))
    held = estimate_pose(det, craters, PosePrior(prior.position_moon, prior.R_moon_from_cam, 11e3, 0.0),
                         scene.camera, config=PoseConfig(sigma_px=0.8))
    assert angular_error_rad(tight.R_moon_from_cam, prior.R_moon_from_cam) < 1e-10
    assert angular_error_rad(box.R_moon_from_cam, prior.R_moon_from_cam) > 1e-5
    # With the attitude pinned the position is the attitude-held fit's.
    assert np.linalg.norm(tight.position_moon - held.position_moon) < 1e-4
    assert tight.sigma_att_deg < 2e-6 * 0.02  # sqrt(3) components of 1e-6 x the half-width


def test_covariance_of_a_noise_free_scene_matches_a_finite_difference_hessian():
    scene, craters = scene_and_craters(8, n=20)
    prior = draw_prior(scene.position_moon, scene.R_moon_from_cam, 11e3, 0.02, np.random.default_rng(8))
    config = PoseConfig(sigma_px=0.7)  # fixed scale: noise-free residuals would estimate ~0
    est = estimate_pose(scene.ellipses, craters, prior, scene.camera, config=config)
    x = unit_parameters(est, prior)
    precision = np.concatenate([np.full(3, config.prior_att_sigma_factor ** -2),
                                np.full(3, config.prior_pos_sigma_factor ** -2)])

    def negative_log_posterior(z: np.ndarray) -> float:  # 0.5 |r / sigma|^2 + 0.5 z^T P z
        res = ellipse_residuals(project_matched(z, craters, prior, scene.camera)[0], scene.ellipses)
        return 0.5 * float(np.sum(res ** 2)) / config.sigma_px ** 2 + 0.5 * float(z @ (precision * z))

    h = 1e-4
    hessian = np.zeros((6, 6))
    eye = np.eye(6) * h
    for i in range(6):
        for j in range(6):
            hessian[i, j] = (negative_log_posterior(x + eye[i] + eye[j]) - negative_log_posterior(x + eye[i] - eye[j])
                             - negative_log_posterior(x - eye[i] + eye[j])
                             + negative_log_posterior(x - eye[i] - eye[j])) / (4 * h * h)
    scale = np.repeat([np.radians(prior.sigma_att_deg), prior.sigma_pos_m], 3)
    expected = np.linalg.inv(hessian) * np.outer(scale, scale)
    np.testing.assert_allclose(est.covariance, expected, rtol=2e-3, atol=1e-6 * np.abs(expected).max())
    assert est.sigma_pos_m == pytest.approx(np.sqrt(np.trace(expected[3:, 3:])), rel=1e-3)


@pytest.mark.parametrize("noise_px", [0.5, 2.0])
def test_noise_scale_is_estimated_from_the_image(noise_px):
    scene, craters = scene_and_craters(9, n=60)
    prior = draw_prior(scene.position_moon, scene.R_moon_from_cam, 11e3, 0.02, np.random.default_rng(9))
    est = estimate_pose(noisy(scene, noise_px, 9), craters, prior, scene.camera)
    assert est.sigma_px == pytest.approx(noise_px, rel=0.2)


def test_covariance_is_calibrated_over_noisy_scenes():
    ratios = []
    for seed in range(12):
        scene, craters = scene_and_craters(100 + seed, n=30)
        prior = draw_prior(scene.position_moon, scene.R_moon_from_cam, 11e3, 0.02, np.random.default_rng(seed))
        est = estimate_pose(noisy(scene, 1.0, seed), craters, prior, scene.camera)
        ratios.append(np.linalg.norm(est.position_moon - scene.position_moon) / est.sigma_pos_m)
    rms = float(np.sqrt(np.mean(np.square(ratios))))
    assert 0.6 < rms < 1.5


def test_held_attitude_has_zero_attitude_covariance():
    scene, craters = scene_and_craters(10, n=25)
    prior = PosePrior(scene.position_moon + 500.0, scene.R_moon_from_cam @ axis_angle_to_matrix(np.array([1e-4, 0, 0])),
                      11e3, 0.0)
    est = estimate_pose(noisy(scene, 1.0, 10), craters, prior, scene.camera)
    assert angular_error_rad(est.R_moon_from_cam, prior.R_moon_from_cam) == 0.0
    assert est.sigma_att_deg == 0.0 and est.sigma_pos_m > 0


def test_estimates_table_carries_the_covariance_columns():
    scene, craters = scene_and_craters(11, n=25)
    prior = draw_prior(scene.position_moon, scene.R_moon_from_cam, 11e3, 0.02, np.random.default_rng(11))
    est = estimate_pose(noisy(scene, 1.0, 11), craters, prior, scene.camera)
    table = estimates_table([1, 2], [est, failed_estimate("cid-failed")], min_inliers=[1000]).to_pydict()
    rows = {(i, m): k for k, (i, m) in enumerate(zip(table["image_id"], table["method"]))}
    assert table["sigma_pos_m"][rows[1, "core"]] == pytest.approx(np.sqrt(np.trace(est.covariance[3:, 3:])))
    assert table["sigma_att_deg"][rows[1, "core"]] == pytest.approx(
        np.degrees(np.sqrt(np.trace(est.covariance[:3, :3]))))
    for key in ((1, "core-1000"), (2, "core")):  # few inliers, failed: no pose, no sigma
        assert np.isnan(table["sigma_pos_m"][rows[key]]) and np.isnan(table["sigma_att_deg"][rows[key]])


def test_fix_scales_are_relative_and_clipped():
    scales = fix_scales(np.array([100.0, 200.0, 200.0, np.nan, 1e5, 1.0]), 6)
    np.testing.assert_allclose(scales, [0.5, 1.0, 1.0, 1.0, 10.0, 0.1])
    np.testing.assert_array_equal(fix_scales(None, 3), np.ones(3))
    np.testing.assert_array_equal(fix_scales(np.array([1.0, 5.0]), 2, ODConfig(weight_by_fix_sigma=False)), np.ones(2))


def test_od_with_equal_fix_sigmas_is_the_unweighted_fit_and_mixed_noise_gains_from_weights():
    t, r, _ = cresent_track(2.0)
    rng = np.random.default_rng(4)
    sigma = rng.choice([100.0, 1000.0], t.size)  # per axis
    fixes = r + rng.normal(size=r.shape) * sigma[:, None]
    plain = determine_orbit(t, fixes, t, MU)
    equal = determine_orbit(t, fixes, t, MU, fix_sigma_m=np.full(t.size, 42.0))
    np.testing.assert_array_equal(equal.position_moon, plain.position_moon)
    weighted = determine_orbit(t, fixes, t, MU, fix_sigma_m=np.sqrt(3.0) * sigma)
    rms = {name: float(np.sqrt(np.mean(np.sum((od.position_moon - r) ** 2, axis=1))))
           for name, od in (("plain", plain), ("weighted", weighted))}
    assert rms["weighted"] < 0.6 * rms["plain"]
    assert weighted.fix_sigma_m[sigma == 1000.0].mean() == pytest.approx(10.0 * weighted.fix_sigma_m[sigma == 100.0].mean())
    assert not weighted.fix_is_outlier.any()


def test_uniform_prior_wider_than_the_image_keeps_the_box_fit():
    # 60 craters at 0.3 px pin the pose far inside a 0.5 deg box: truncation removes nothing,
    # so the posterior mean is the fit (to Monte Carlo error) and its spread the Laplace covariance.
    scene, craters = scene_and_craters(12, n=60)
    prior = draw_prior(scene.position_moon, scene.R_moon_from_cam, 11e3, 0.5, np.random.default_rng(12))
    det = noisy(scene, 0.3, 12)
    box = estimate_pose(det, craters, prior, scene.camera, config=PoseConfig(prior="box"))
    uniform = estimate_pose(det, craters, prior, scene.camera, config=PoseConfig(prior="uniform"))
    assert np.linalg.norm(uniform.position_moon - box.position_moon) < 0.1 * box.sigma_pos_m
    assert uniform.sigma_pos_m == pytest.approx(box.sigma_pos_m, rel=0.1)


def test_uniform_prior_narrower_than_the_image_gives_the_box_centre_and_its_spread():
    # A 2e-4 deg box is far inside what 25 craters at 1 px can resolve: the posterior is the
    # uniform box itself, mean at the prior attitude, variance h^2 / 3 per component.
    scene, craters = scene_and_craters(13, n=25)
    h_deg = 2e-4
    prior = draw_prior(scene.position_moon, scene.R_moon_from_cam, 11e3, h_deg, np.random.default_rng(13))
    det = noisy(scene, 1.0, 13)
    uniform = estimate_pose(det, craters, prior, scene.camera, config=PoseConfig(prior="uniform"))
    box = estimate_pose(det, craters, prior, scene.camera, config=PoseConfig(prior="box"))
    h = np.radians(h_deg)
    assert np.diag(uniform.covariance[:3, :3]) == pytest.approx(np.full(3, h * h / 3.0), rel=0.15)
    assert angular_error_rad(uniform.R_moon_from_cam, prior.R_moon_from_cam) < 0.2 * h
    # ... where the box fit itself sits far off the centre (so the assertion above can fail).
    assert angular_error_rad(box.R_moon_from_cam, prior.R_moon_from_cam) > 0.5 * h


def test_uniform_prior_tighter_than_the_image_in_position_too_is_the_box():
    # A 5 m position box and a 2e-4 deg attitude box, both far inside what 30 craters at 1 px
    # resolve: the posterior is the whole box, so sigma_pos_m is its uniform spread, sqrt(3 h^2 / 3) = h.
    scene, craters = scene_and_craters(3, n=30)
    prior = draw_prior(scene.position_moon, scene.R_moon_from_cam, 5.0, 2e-4, np.random.default_rng(3))
    est = estimate_pose(noisy(scene, 1.0, 3), craters, prior, scene.camera, config=PoseConfig(prior="uniform"))
    assert est.sigma_pos_m == pytest.approx(5.0, rel=0.1)
    assert np.linalg.norm(est.position_moon - prior.position_moon) < 0.2 * 5.0
