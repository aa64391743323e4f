"""The noisy-fit safeguard: a pose whose residual noise is far above the run's is dropped (issue 22).

A self-consistent wrong identification keeps every match as an inlier (the Tukey threshold follows
the image's own residuals), so only its noise estimate tells it from a right one.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import stella.sequential as sq
from stella.locate import NOISY_FIT_MIN_IMAGES, LocateConfig, estimates_table, noisy_fit_limit, reject_noisy_fits
from stella.types import PoseEstimate, failed_estimate


def posed(sigma_px: float, n: int = 40) -> PoseEstimate:
    return PoseEstimate("ok", np.full(3, 1.8e6), np.eye(3), n_matches=n, n_inliers=n, sigma_px=sigma_px,
                        covariance=np.eye(6))


def test_the_limit_is_the_ratio_times_the_median_of_finite_sigmas_and_needs_enough_images():
    sigmas = [1.0] * 6 + [2.0] * 5 + [math.nan]  # 11 finite: median 1.0
    assert noisy_fit_limit(sigmas, 3.0) == pytest.approx(3.0)
    assert noisy_fit_limit(sigmas[:NOISY_FIT_MIN_IMAGES - 1], 3.0) == math.inf
    assert noisy_fit_limit(sigmas, 0.0) == math.inf


def test_a_run_drops_the_one_pose_whose_noise_is_five_times_the_median_and_keeps_the_rest():
    rng = np.random.default_rng(3)
    run = [posed(s) for s in rng.uniform(0.8, 1.4, 20)] + [posed(5.7, n=46), failed_estimate("cid-failed")]
    out = reject_noisy_fits(run, 3.0)
    assert [e.status for e in out] == ["ok"] * 20 + ["noisy-fit", "cid-failed"]
    assert out[20].n_inliers == 46 and not out[20].ok
    # Just under the limit stays: 2.9 x a median of 1.0.
    assert reject_noisy_fits([posed(1.0)] * 12 + [posed(2.9)], 3.0)[-1].ok
    # Off, or too few posed images to judge: nothing is dropped.
    assert all(e.status != "noisy-fit" for e in reject_noisy_fits(run, 0.0))
    assert reject_noisy_fits([posed(1.0)] * (NOISY_FIT_MIN_IMAGES - 2) + [posed(9.0)], 3.0)[-1].ok


def test_a_noisy_fit_has_no_pose_in_the_estimates_and_its_own_status():
    table = estimates_table([1, 2], reject_noisy_fits([posed(1.0)] * 11 + [posed(8.0)], 3.0)[-2:], min_inliers=[6])
    rows = table.to_pylist()
    assert [(r["image_id"], r["method"], r["status"]) for r in rows] == [
        (1, "core", "ok"), (1, "core-6", "ok"), (2, "core", "noisy-fit"), (2, "core-6", "noisy-fit")]
    assert all(math.isnan(r["x_m"]) for r in rows if r["image_id"] == 2)
    assert math.isfinite(rows[0]["x_m"])


def test_the_sequential_track_screens_causally_against_earlier_fixes_only():
    track = sq.Track()
    for k in range(NOISY_FIT_MIN_IMAGES - 1):
        track.add(float(k), posed(1.0), 6)
    # Nine earlier fixes: too few to judge.
    assert track.screen(posed(6.0), 3.0).ok
    track.add(9.0, posed(1.0), 6)
    screened = track.screen(posed(6.0), 3.0)
    assert screened.status == "noisy-fit"
    track.add(10.0, screened, 6)
    assert track.misses == 1 and len(track.positions) == NOISY_FIT_MIN_IMAGES
    assert track.screen(posed(2.5), 3.0).ok
    assert track.screen(posed(6.0), 0.0).ok


def test_the_ratio_is_a_checked_config_value():
    assert LocateConfig().noisy_fit_ratio == 3.0
    with pytest.raises(Exception, match="noisy_fit_ratio"):
        LocateConfig(noisy_fit_ratio=-1.0).validate()
