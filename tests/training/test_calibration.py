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
