"""STELLA-OD core: initial orbit, propagators and their Jacobians, the batch fit, gating.

Everything here runs in an inertial frame (no SPICE); frames and files are in test_od_frames.py
and test_od_cli.py.
"""

from __future__ import annotations

import numpy as np
import pytest

from stella.errors import ConfigError
from stella.geometry.kepler import elements_to_state, propagate_two_body, state_to_elements
from stella.od import ODConfig, determine_orbit
from stella.od.fit import FitSettings
from stella.od.gating import gate_fixes
from stella.od.gibbs import circular_initial_orbit, gibbs_velocity, herrick_gibbs_velocity, initial_orbit
from stella.od.propagators import J2Propagator, TwoBodyPropagator, j2_acceleration, j2_gravity_gradient, two_body_position_jacobian

MU = 4902.800066e9  # DE421 lunar GM (m^3/s^2)
# The CRESENT-365 orbit (paper section 3.2 / issue 7): near-circular, polar.
CRESENT = dict(a_m=1837.7e3, e=3.8e-4, i_rad=np.radians(90.0), raan_rad=np.radians(227.0),
               argp_rad=np.radians(295.0), nu_rad=np.radians(91.0))


def cresent_state() -> np.ndarray:
    r, v = elements_to_state(mu_m3_s2=MU, **CRESENT)
    return np.concatenate([r, v])


def cresent_track(days: float, step_s: float = 1200.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = np.arange(0.0, days * 86400.0, step_s)
    x = cresent_state()
    r, v = propagate_two_body(x[:3], x[3:], t, MU)
    return t, r, v


# ---- Gibbs and Herrick-Gibbs ---------------------------------------------------------------

def test_gibbs_reproduces_curtis_example_5_1():
    # Curtis, Orbital Mechanics for Engineering Students, Example 5.1 (Earth, km and km/s):
    # v2 = (-6.2174, -4.0122, 1.5990) km/s.
    r1 = np.array([-294.32, 4265.1, 5986.7])
    r2 = np.array([-1365.5, 3637.6, 6346.8])
    r3 = np.array([-2940.3, 2473.7, 6555.8])
    v2 = gibbs_velocity(r1, r2, r3, 398600.0)
    np.testing.assert_allclose(v2, [-6.2174, -4.0122, 1.5990], atol=2e-4)


def test_gibbs_reproduces_velocity_of_cresent_orbit():
    t = np.array([0.0, 1200.0, 2400.0])
    x = cresent_state()
    r, v = propagate_two_body(x[:3], x[3:], t, MU)
    v2 = gibbs_velocity(r[0], r[1], r[2], MU)
    np.testing.assert_allclose(v2, v[1], atol=1e-8)  # exact up to round-off (m/s)


def test_herrick_gibbs_for_close_fixes_is_better_than_gibbs():
    t = np.array([0.0, 10.0, 20.0])  # 0.5 deg apart
    x = cresent_state()
    r, v = propagate_two_body(x[:3], x[3:], t, MU)
    v_hg = herrick_gibbs_velocity(r[0], r[1], r[2], t[0], t[1], t[2], MU)
    assert np.linalg.norm(v_hg - v[1]) < 1e-6   # truncation O(dt^4) of a 7,000 s orbit
    # With 1 m of noise Gibbs' geometry degenerates (about 12 m/s error); Herrick-Gibbs stays
    # near noise / dt = 0.1 m/s.
    rng = np.random.default_rng(0)
    noisy = [r + rng.normal(0.0, 1.0, r.shape) for _ in range(30)]
    err_hg = np.median([np.linalg.norm(herrick_gibbs_velocity(*n, *t, MU) - v[1]) for n in noisy])
    err_gibbs = np.median([np.linalg.norm(gibbs_velocity(*n, MU) - v[1]) for n in noisy])
    assert err_hg < 0.2 and err_gibbs > 20 * err_hg


def test_initial_orbit_survives_outliers():
    t, r, _ = cresent_track(1.0)
    rng = np.random.default_rng(3)
    fixes = r + rng.normal(0.0, 100.0, r.shape)
    fixes[::4] += 50e3  # every fourth fix 50 km off
    reference = float(np.median(t))
    init = initial_orbit(t, fixes, reference, MU, 3600.0)
    x = cresent_state()
    r_ref, _ = propagate_two_body(x[:3], x[3:], np.array([reference]), MU)
    assert init is not None and init.n_candidates > 3
    assert np.linalg.norm(init.state[:3] - r_ref[0]) < 3e3


def test_circular_initial_orbit_bridges_one_fix_a_day():
    t_all, r_all, _ = cresent_track(60.0)
    pick = np.arange(0, t_all.size, 72) + 17  # one fix a day: 12 revolutions between fixes
    t, r = t_all[pick], r_all[pick]
    reference = float(np.median(t))
    x = cresent_state()
    r_ref, _ = propagate_two_body(x[:3], x[3:], np.array([reference]), MU)
    errors = [np.linalg.norm(c[:3] - r_ref[0]) for c in circular_initial_orbit(t, r, reference, MU)]
    assert min(errors) < 3.0 * CRESENT["a_m"] * CRESENT["e"]  # off only by the eccentricity


# ---- propagators ---------------------------------------------------------------------------

@pytest.mark.parametrize("e", [0.0, 3.8e-4, 0.3])
def test_analytic_jacobian_matches_finite_differences_over_a_year(e):
    r0, v0 = elements_to_state(1837.7e3, e, np.radians(90.0), 1.0, 2.0, 0.5, MU)
    x = np.concatenate([r0, v0])
    dt = np.linspace(-1.6e7, 1.6e7, 41)
    analytic = two_body_position_jacobian(r0, v0, dt, MU)
    _, numeric = TwoBodyPropagator(MU, jacobian="finite-difference").positions_and_jacobian(x, dt)
    scale = np.max(np.abs(numeric), axis=(1, 2))[:, None, None]
    assert np.max(np.abs(analytic - numeric) / scale) < 1e-6


def test_j2_propagator_without_j2_matches_two_body():
    x = cresent_state()
    dt = np.array([-43200.0, 0.0, 3000.0, 86400.0])
    r_j2, jac_j2 = J2Propagator(MU, j2=0.0).positions_and_jacobian(x, dt)
    r_kep, jac_kep = TwoBodyPropagator(MU).positions_and_jacobian(x, dt)
    assert np.max(np.linalg.norm(r_j2 - r_kep, axis=1)) < 1e-3  # m after a day
    np.testing.assert_allclose(jac_j2, jac_kep, rtol=0, atol=1e-5 * np.max(np.abs(jac_kep)))


def test_j2_gravity_gradient_matches_finite_differences():
    r = np.array([1.2e6, -0.7e6, 1.1e6])
    pole = np.array([0.0, 0.0, 1.0])
    grad = j2_gravity_gradient(r, MU, 2.03e-4, 1.738e6, pole)
    h = 1.0
    numeric = np.stack([(j2_acceleration(r + h * e, MU, 2.03e-4, 1.738e6, pole)
                         - j2_acceleration(r - h * e, MU, 2.03e-4, 1.738e6, pole)) / (2 * h) for e in np.eye(3)], axis=1)
    np.testing.assert_allclose(grad, numeric, rtol=1e-7)


def test_j2_node_regression_matches_the_secular_rate():
    # Vallado eq. 9-41: dRAAN/dt = -3/2 n J2 (R/p)^2 cos i.
    j2, radius, a, inc = 2.033e-4, 1.738e6, 1837.7e3, np.radians(60.0)
    r0, v0 = elements_to_state(a, 1e-4, inc, 0.3, 0.0, 0.0, MU)
    days = 2.0
    r, v = J2Propagator(MU, j2=j2, radius_m=radius).propagate(np.concatenate([r0, v0]), np.array([days * 86400.0]))
    raan = state_to_elements(r[0], v[0], MU).raan_rad - 0.3
    n = np.sqrt(MU / a ** 3)
    expected = -1.5 * n * j2 * (radius / a) ** 2 * np.cos(inc) * days * 86400.0
    assert abs(raan - expected) < 0.03 * abs(expected)


# ---- the fit -------------------------------------------------------------------------------

def test_fit_recovers_noise_free_orbit_to_millimetres():
    t, r, _ = cresent_track(3.0)
    keep = np.random.default_rng(0).random(t.size) < 0.5
    od = determine_orbit(t[keep], r[keep], t, MU)
    assert od.converged
    assert np.max(np.linalg.norm(od.position_moon - r, axis=1)) < 1e-3
    assert not od.fix_is_outlier.any()


def test_paper_objective_recovers_noise_free_orbit():
    t, r, _ = cresent_track(2.0)
    od = determine_orbit(t[::2], r[::2], t, MU, ODConfig(fit=FitSettings(loss="mean-distance")))
    assert np.max(np.linalg.norm(od.position_moon - r, axis=1)) < 0.05


def test_outliers_are_flagged_and_ignored():
    t, r, _ = cresent_track(2.0)
    rng = np.random.default_rng(11)
    fixes = r + rng.normal(0.0, 300.0, r.shape)
    bad = rng.random(t.size) < 0.15
    direction = rng.normal(size=r.shape)
    fixes[bad] += 10e3 * direction[bad] / np.linalg.norm(direction[bad], axis=1, keepdims=True)
    od = determine_orbit(t, fixes, t, MU)
    np.testing.assert_array_equal(od.fix_is_outlier, bad)
    error = np.linalg.norm(od.position_moon - r, axis=1)
    assert np.sqrt(np.mean(error ** 2)) < 3.0 * np.sqrt(np.mean(od.sigma_pos_m ** 2)) + 1.0
    assert 250.0 < od.arcs[0].sigma_fix_m < 350.0     # the per-axis noise, estimated
    assert not od.fix_gate_keep[bad].any() and od.fix_gate_keep[~bad].mean() > 0.99


def test_sliding_windows_recover_noise_free_orbit():
    t, r, _ = cresent_track(4.0)
    od = determine_orbit(t[::2], r[::2], t, MU, ODConfig(window_days=1.0))
    assert len(od.arcs) == 4 and set(np.unique(od.window_index)) == {0, 1, 2, 3}
    assert np.max(np.linalg.norm(od.position_moon - r, axis=1)) < 1e-3


def test_j2_fit_recovers_a_j2_orbit_that_two_body_cannot():
    x = cresent_state()
    t = np.arange(0.0, 0.5 * 86400.0, 600.0)
    r, _ = J2Propagator(MU).propagate(x, t)
    od_j2 = determine_orbit(t, r, t, MU, ODConfig(propagator="j2", fit=FitSettings(tolerance_m=1e-4)))
    od_kep = determine_orbit(t, r, t, MU)
    assert np.max(np.linalg.norm(od_j2.position_moon - r, axis=1)) < 1e-2
    # J2's short-period terms (J2 (R/a)^2 a, about 300 m here) are not a Kepler orbit.
    assert np.max(np.linalg.norm(od_kep.position_moon - r, axis=1)) > 20.0


def test_config_rejects_bad_values_by_name():
    with pytest.raises(ConfigError, match="fit.loss"):
        ODConfig(fit=FitSettings(loss="l2")).validate()
    with pytest.raises(ConfigError, match="window_days"):
        ODConfig(window_days=-1.0).validate()


def test_gate_distance_is_the_mahalanobis_distance():
    residual = np.array([[0.0, 0.0, 500.0], [30.0, 40.0, 0.0]])
    covariance = np.stack([np.diag([1.0, 1.0, 300.0 ** 2 - 400.0 ** 2 + 400.0 ** 2]), np.zeros((3, 3))])
    distance, keep = gate_fixes(residual, covariance, sigma_fix_m=400.0, k=1.0)
    np.testing.assert_allclose(distance, [1.0, 50.0 / 400.0])   # 500 / sqrt(400^2 + 300^2) = 1
    np.testing.assert_array_equal(keep, [True, True])
    assert not gate_fixes(residual, covariance, 400.0, k=0.99)[1][0]
