"""The detector's ellipse calibration: ``train calibrate`` measures it, ``stella detect`` subtracts it."""

from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest

from stella.errors import InputError
from stella.io.dataset import Dataset
from training.checkpoint import apply_ellipse_bias, ellipse_bias, load_checkpoint
from training.evaluation import calibrate_checkpoint, evaluate_checkpoint


def test_apply_ellipse_bias_subtracts_and_keeps_the_axes_ordered():
    ellipses = np.array([[10.0, 20.0, 5.0, 4.0, 0.3], [1.0, 2.0, 3.0, 2.95, 1.0]])
    out = apply_ellipse_bias(ellipses, np.array([0.5, -0.25, 0.1, -0.1]))
    np.testing.assert_allclose(out[0], [9.5, 20.25, 4.9, 4.1, 0.3])
    # 2.9 < 3.05: the axes swap and the angle turns by pi/2.
    np.testing.assert_allclose(out[1], [0.5, 2.25, 3.05, 2.9, 1.0 + np.pi / 2])
    np.testing.assert_array_equal(apply_ellipse_bias(ellipses, np.zeros(4)), ellipses)


def test_a_checkpoint_without_calibration_has_a_zero_bias(smoke_run):
    assert not np.any(ellipse_bias(load_checkpoint(smoke_run / "best.pt")))


def test_calibrate_stores_the_median_error_and_the_calibrated_fits_have_none(smoke_run, smoke_dataset, tmp_path):
    plain = evaluate_checkpoint(smoke_run / "best.pt", smoke_dataset, split="all", progress=False,
                                threshold=load_checkpoint(smoke_run / "best.pt")["threshold"])
    raw = plain["ellipse_bias_raw_px"]
    out = tmp_path / "calibrated.pt"
    bias = calibrate_checkpoint(smoke_run / "best.pt", smoke_dataset, out, split="all", progress=False,
                                min_true_positives=1)
    for k in ("x_px", "y_px", "a_px", "b_px"):
        assert bias[k] == pytest.approx(raw[k], abs=1e-12)
    assert bias["true_positives"] == raw["true_positives"] > 0
    stored = load_checkpoint(out)
    np.testing.assert_allclose(ellipse_bias(stored), [raw[k] for k in ("x_px", "y_px", "a_px", "b_px")])
    # The same fits with the median subtracted: their median error is zero.
    after = evaluate_checkpoint(out, smoke_dataset, split="all", progress=False, threshold=stored["threshold"])
    quality = after["ellipse_quality"]
    assert quality["x_error_px"]["median"] == pytest.approx(0.0, abs=1e-9)
    assert quality["y_error_px"]["median"] == pytest.approx(0.0, abs=1e-9)
    assert after["ellipse_bias_raw_px"]["x_px"] == pytest.approx(raw["x_px"], abs=1e-12)  # raw stays raw


def test_calibrate_needs_enough_true_positives(smoke_run, smoke_dataset, tmp_path):
    with pytest.raises(InputError, match="a calibration needs at least 100000"):
        calibrate_checkpoint(smoke_run / "best.pt", smoke_dataset, tmp_path / "c.pt", split="all", progress=False,
                             min_true_positives=100000)
    assert not (tmp_path / "c.pt").exists()


def test_stella_detect_subtracts_the_calibration(smoke_run, smoke_dataset, tmp_path):
    from stella.detect import detect_images, images_of_dataset
    from training.checkpoint import save_checkpoint

    ckpt = load_checkpoint(smoke_run / "best.pt")
    shifted = tmp_path / "shifted.pt"
    save_checkpoint(shifted, {**ckpt, "ellipse_bias": {"x_px": 0.25, "y_px": -0.5, "a_px": 0.0, "b_px": 0.0}})
    items = images_of_dataset(Dataset(smoke_dataset))
    plain = detect_images(smoke_run / "best.pt", items, tmp_path / "plain.parquet", progress=False).out
    moved = detect_images(shifted, items, tmp_path / "moved.parquet", progress=False).out
    p, m = pq.read_table(plain).to_pydict(), pq.read_table(moved).to_pydict()
    assert len(p["x_px"]) == len(m["x_px"]) > 0
    np.testing.assert_allclose(np.array(m["x_px"]), np.array(p["x_px"]) - 0.25, atol=1e-9)
    np.testing.assert_allclose(np.array(m["y_px"]), np.array(p["y_px"]) + 0.5, atol=1e-9)
    np.testing.assert_array_equal(m["a_px"], p["a_px"])


def test_the_solar_angle_table_recovers_a_bias_along_the_sun_and_detect_subtracts_it():
    from training.checkpoint import ellipse_offsets
    from training.evaluation import MIN_BIN_TRUE_POSITIVES, SOLAR_BINS_DEG, _solar_angle_table

    rng = np.random.default_rng(5)
    n = 4 * MIN_BIN_TRUE_POSITIVES
    azimuth = rng.uniform(0.0, 2 * np.pi, n)
    ux, uy = np.cos(azimuth), np.sin(azimuth)
    solar = rng.choice([50.0, 80.0], n)
    along = np.where(solar > 75.0, 0.8, 0.1)  # masks pulled towards the lit rim, more under a low Sun
    constant = np.array([0.2, -0.1, -0.15, -0.1])
    noise = rng.normal(0.0, 0.05, (n, 4))
    rows = np.column_stack([constant[0] + along * ux + noise[:, 0], constant[1] + along * uy + noise[:, 1],
                            constant[2] + np.where(solar > 75, -0.3, 0.0) + noise[:, 2], constant[3] + noise[:, 3],
                            ux, uy, solar])
    table = _solar_angle_table(rows, constant)
    k50, k80 = (int(np.searchsorted(SOLAR_BINS_DEG, v, side="right")) - 1 for v in (50.0, 80.0))
    assert table["along_sun_px"][k50] == pytest.approx(0.1, abs=0.02)
    assert table["along_sun_px"][k80] == pytest.approx(0.8, abs=0.02)
    assert table["across_sun_px"][k80] == pytest.approx(0.0, abs=0.02)
    assert table["a_px"][k80] == pytest.approx(-0.3, abs=0.02)
    assert table["true_positives"][0] == 0 and table["along_sun_px"][0] == 0.0  # no data: no correction
    checkpoint = {"ellipse_bias": {**dict(zip(("x_px", "y_px", "a_px", "b_px"), constant)), "by_solar_angle": table}}
    # A crater under a low Sun shining from +y (down the image): its offset is the constant plus 0.8 px along +y.
    np.testing.assert_allclose(ellipse_offsets(checkpoint, (0.0, 1.0, 80.0)),
                               constant + [-table["across_sun_px"][k80], table["along_sun_px"][k80], table["a_px"][k80],
                                           table["b_px"][k80]],
                               atol=1e-12)
    np.testing.assert_allclose(ellipse_offsets(checkpoint, None), constant)
    np.testing.assert_allclose(ellipse_offsets(checkpoint, (np.nan, np.nan, 80.0)), constant)
    assert _solar_angle_table(np.column_stack([rows[:, :4], np.full((n, 3), np.nan)]), constant) is None


def test_sun_in_images_points_at_the_sun_in_the_image():
    import types

    import pyarrow as pa

    from stella.detect import sun_in_images

    # Camera axes: +x right, +y down, +z boresight. Rotated 90 deg about the boresight, the Moon's
    # +x is the camera's -y (up the image).
    quarter = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # R_moon_from_cam
    poses = types.SimpleNamespace(
        image_id=np.array([4, 9, 11]), R_moon_from_cam=np.stack([np.eye(3), quarter, np.eye(3)]),
        sun_moon=np.array([[0.6, 0.0, 0.8], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]),
        table=pa.table({"solar_angle_deg": [30.0, 80.0, 10.0]}))
    sun = sun_in_images(poses)
    np.testing.assert_allclose(sun[4], (1.0, 0.0, 30.0), atol=1e-12)
    np.testing.assert_allclose(sun[9], (0.0, -1.0, 80.0), atol=1e-12)
    assert np.isnan(sun[11][0]) and np.isnan(sun[11][1])  # the Sun straight along the boresight
