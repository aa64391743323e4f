"""The detector's ellipse calibration: ``train calibrate`` measures it, ``stella detect`` subtracts it."""

from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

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
    # At the tables' own gate (IoU > 0.5) the samples are evaluate's true positives.
    bias = calibrate_checkpoint(smoke_run / "best.pt", smoke_dataset, out, split="all", progress=False,
                                min_true_positives=1, match_iou=0.5)
    for k in ("x_px", "y_px", "a_px", "b_px"):
        assert bias[k] == pytest.approx(raw[k], abs=1e-12)
    assert bias["true_positives"] == raw["true_positives"] > 0
    assert bias["match_iou"] == 0.5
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


def test_the_size_table_recovers_an_error_that_grows_with_the_crater_and_detect_subtracts_it_by_size():
    from training.checkpoint import image_offsets
    from training.evaluation import CALIBRATION_SIZE_EDGES_PX, MIN_SIZE_BIN_TRUE_POSITIVES, _size_table

    rng = np.random.default_rng(7)
    n = 6 * MIN_SIZE_BIN_TRUE_POSITIVES
    a_fit = rng.choice([7.0, 25.0], n)
    constant = np.array([0.1, 0.2, -0.5, 0.3])
    shrink = np.where(a_fit > 20, -3.0, 0.0)  # large craters' masks fall 3 px short of the rim
    noise = rng.normal(0.0, 0.05, (n, 4))
    rows = np.column_stack([constant[0] + noise[:, 0], constant[1] + noise[:, 1], constant[2] + shrink + noise[:, 2],
                            constant[3] + noise[:, 3], np.full((n, 3), np.nan), a_fit])
    bias = dict(zip(("x_px", "y_px", "a_px", "b_px"), np.median(rows[:, :4], axis=0)))
    table = _size_table(rows, bias)
    k7, k25 = (int(np.searchsorted(CALIBRATION_SIZE_EDGES_PX, v, side="right")) - 1 for v in (7.0, 25.0))
    assert table["true_positives"][k7] + table["true_positives"][k25] == n
    # What the constant leaves: the constant is the median over both sizes, so each bin holds the rest.
    assert bias["a_px"] + table["a_px"][k7] == pytest.approx(-0.5, abs=0.03)
    assert bias["a_px"] + table["a_px"][k25] == pytest.approx(-3.5, abs=0.03)
    assert table["x_px"][k25] == pytest.approx(0.0, abs=0.03) and table["a_px"][0] == 0.0  # an empty bin: nothing
    assert table["along_sun_px"] == [0.0] * len(table["x_px"])  # no image had a Sun
    offsets = image_offsets({"ellipse_bias": {**bias, "by_size": table}})
    assert offsets.shape == (len(CALIBRATION_SIZE_EDGES_PX) + 1, 5)
    ellipses = np.array([[100.0, 100.0, 7.0, 5.0, 0.0], [200.0, 200.0, 25.0, 20.0, 0.0], [9.0, 9.0, 2.0, 2.0, 0.0]])
    out = apply_ellipse_bias(ellipses, offsets)
    assert out[0, 2] == pytest.approx(7.5, abs=0.03)  # -0.5 px short: 0.5 added
    assert out[1, 2] == pytest.approx(28.5, abs=0.03)  # -3.5 px short: 3.5 added
    np.testing.assert_allclose(out[2, :4], ellipses[2, :4] - [bias[k] for k in ("x_px", "y_px", "a_px", "b_px")])
    # Without a size table the offsets are the constant, as before.
    np.testing.assert_allclose(image_offsets({"ellipse_bias": bias}), [bias[k] for k in ("x_px", "y_px", "a_px", "b_px")])
    assert _size_table(rows[:10], bias) is None  # too few for any bin


def test_a_size_row_turns_its_centre_error_with_the_sun():
    """A large crater's mask is pulled along the Sun: the size table keeps that along/across the Sun and
    turns it into each image's frame; an image without a Sun gets the image-frame median instead."""
    from training.checkpoint import image_offsets
    from training.evaluation import CALIBRATION_SIZE_EDGES_PX, MIN_SIZE_BIN_TRUE_POSITIVES, _size_table

    rng = np.random.default_rng(11)
    n = 4 * MIN_SIZE_BIN_TRUE_POSITIVES
    azimuth = rng.uniform(0.0, 2 * np.pi, n)
    ux, uy = np.cos(azimuth), np.sin(azimuth)
    pull = 1.5  # px along the Sun, craters of 25 px only
    rows = np.column_stack([pull * ux, pull * uy, np.zeros(n), np.zeros(n), ux, uy, np.full(n, 50.0),
                            np.full(n, 25.0)])
    rows[:, :4] += rng.normal(0.0, 0.05, (n, 4))
    table = _size_table(rows, {"x_px": 0.0, "y_px": 0.0, "a_px": 0.0, "b_px": 0.0})
    k = int(np.searchsorted(CALIBRATION_SIZE_EDGES_PX, 25.0, side="right")) - 1
    assert table["along_sun_px"][k] == pytest.approx(pull, abs=0.03)
    assert table["across_sun_px"][k] == pytest.approx(0.0, abs=0.03)
    assert abs(table["x_px"][k]) < 0.3 and abs(table["y_px"][k]) < 0.3  # all azimuths: no fixed image direction
    checkpoint = {"ellipse_bias": {"x_px": 0.0, "y_px": 0.0, "a_px": 0.0, "b_px": 0.0, "by_size": table}}
    crater = np.array([[300.0, 300.0, 25.0, 24.0, 0.0]])
    sun_down = apply_ellipse_bias(crater, image_offsets(checkpoint, (0.0, 1.0, 50.0)))  # Sun towards +y
    np.testing.assert_allclose(sun_down[0, :2], [300.0, 300.0 - pull], atol=0.05)
    dark = apply_ellipse_bias(crater, image_offsets(checkpoint, None))
    np.testing.assert_allclose(dark[0, :2], [300.0 - table["x_px"][k], 300.0 - table["y_px"][k]], atol=1e-9)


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


def test_the_calibration_samples_of_catalogue_craters_leave_out_the_background_labels():
    """Navigation matches catalogue craters only, so ``train calibrate`` measures their bias by default."""
    from training.evaluation import _true_positive_errors

    gt = np.array([[10.0, 10.0, 5.0, 4.0, 0.0], [50.0, 50.0, 8.0, 6.0, 0.0], [90.0, 20.0, 6.0, 6.0, 0.0]])
    fits = gt[[2, 0, 1]] + np.array([[0.5, 0, 0, 0, 0], [1.0, 0, 0, 0, 0], [2.0, 0, 0, 0, 0]])
    record = {"image_id": 1, "scores": np.array([0.9, 0.8, 0.3]), "matched": np.array([2, 0, 1]), "gt": gt,
              "fits": fits, "in_catalogue": np.array([False, True, True])}
    every = _true_positive_errors([record], 0.5, {}, {})[1]
    catalogue = _true_positive_errors([record], 0.5, {}, {}, catalogue_only=True)[1]
    assert [row[0] for row in every] == [0.5, 1.0]  # the third detection is below the threshold
    assert [row[0] for row in catalogue] == [0.5]  # label 0 is a background crater
    unflagged = {k: v for k, v in record.items() if k != "in_catalogue"}  # older records: every label counts
    assert [row[0] for row in _true_positive_errors([unflagged], 0.5, {}, {}, catalogue_only=True)[1]] == [0.5, 1.0]


def test_calibrate_says_which_labels_it_measured_and_refuses_others(smoke_run, smoke_dataset, tmp_path):
    bias = calibrate_checkpoint(smoke_run / "best.pt", smoke_dataset, tmp_path / "c.pt", split="all",
                                progress=False, min_true_positives=1)
    assert bias["labels"] == "catalogue" and load_checkpoint(tmp_path / "c.pt")["ellipse_bias"]["labels"] == "catalogue"
    with pytest.raises(InputError, match="--labels, 'some': must be catalogue or all"):
        calibrate_checkpoint(smoke_run / "best.pt", smoke_dataset, tmp_path / "d.pt", split="all", progress=False,
                             labels="some")
    assert not (tmp_path / "d.pt").exists()


def test_a_censoring_gate_understates_a_shrunk_detectors_bias_and_the_looser_gate_measures_it():
    """Masks at scale s of concentric circular labels have IoU s^2: IoU > 0.5 keeps only s > 0.71, so a detector
    whose masks are 0.72 of their craters on median looks almost unbiased there; the calibration's gate of 0.3
    (train calibrate's default) keeps nearly all of them and its median finds the shrinkage."""
    from training.engine import greedy_match
    from training.evaluation import CALIBRATION_MATCH_IOU, MATCH_IOU, _true_positive_errors

    rng = np.random.default_rng(3)
    n = 400
    radius = rng.uniform(5.0, 15.0, n)
    scale = rng.normal(0.72, 0.08, n)
    gt = np.column_stack([np.arange(n) * 100.0, np.zeros(n), radius, radius, np.zeros(n)])
    fits = gt.copy()
    fits[:, 2:4] *= scale[:, None]
    iou = np.zeros((n, n))
    iou[np.arange(n), np.arange(n)] = np.minimum(scale, 1 / scale) ** 2  # each detection lies on its own crater
    record = {"image_id": 1, "scores": np.linspace(0.99, 0.9, n), "gt": gt, "fits": fits,
              "matched": greedy_match(iou, MATCH_IOU), "sampled": greedy_match(iou, CALIBRATION_MATCH_IOU)}
    tight = np.array(_true_positive_errors([record], 0.5, {}, {})[1])
    loose = np.array(_true_positive_errors([record], 0.5, {}, {}, matches="sampled")[1])
    true_median = np.median(fits[:, 2] - gt[:, 2])
    assert len(loose) > 0.95 * n and len(tight) < 0.65 * n
    assert abs(np.median(loose[:, 2]) - true_median) < 0.1
    assert np.median(tight[:, 2]) - true_median > 0.3  # the censored median understates the shrinkage


def test_calibrate_keeps_its_gate_and_refuses_a_gate_that_is_no_iou(smoke_run, smoke_dataset, tmp_path):
    loose = calibrate_checkpoint(smoke_run / "best.pt", smoke_dataset, tmp_path / "c.pt", split="all",
                                 progress=False, min_true_positives=1, labels="all")
    tight = calibrate_checkpoint(smoke_run / "best.pt", smoke_dataset, tmp_path / "t.pt", split="all",
                                 progress=False, min_true_positives=1, labels="all", match_iou=0.5)
    assert loose["match_iou"] == 0.3 and load_checkpoint(tmp_path / "c.pt")["ellipse_bias"]["match_iou"] == 0.3
    assert loose["true_positives"] >= tight["true_positives"]
    for bad in (0.0, 1.2, "x"):
        with pytest.raises(InputError, match=r"--match-iou, .*: must be a mask IoU in \(0, 0.95\]"):
            calibrate_checkpoint(smoke_run / "best.pt", smoke_dataset, tmp_path / "d.pt", split="all",
                                 progress=False, match_iou=bad)
    assert not (tmp_path / "d.pt").exists()


def test_train_threshold_re_picks_the_best_f1_threshold_and_keeps_the_weights_and_calibration(
        smoke_run, smoke_dataset, tmp_path, run_cli):
    """``train threshold`` moves the operating point to the best F1 of another split, by train cda's rule (the
    lowest threshold of the highest F1), and records where it came from; the weights and the calibration stay."""
    from training.checkpoint import model_card, save_checkpoint
    from training.cli import app

    ckpt = load_checkpoint(smoke_run / "best.pt")
    calibrated_at = {"x_px": 0.25, "y_px": -0.5, "a_px": 0.0, "b_px": 0.0, "threshold": 0.95}
    far = tmp_path / "far.pt"  # an operating point far from any best F1
    save_checkpoint(far, {**ckpt, "threshold": 0.95, "ellipse_bias": calibrated_at})
    sweep = evaluate_checkpoint(far, smoke_dataset, split="all", progress=False)["sweep"]
    f1 = np.array(sweep["f1"])
    expected = float(sweep["threshold"][int(np.flatnonzero(f1 == f1.max())[0])])
    assert f1.max() > f1[sweep["threshold"].index(0.95)]  # the sweep has a better point than the given one

    out = tmp_path / "picked.pt"
    code, stdout, err = run_cli(app, ["threshold", "--checkpoint", far, "--dataset", smoke_dataset, "--split", "all",
                                      "--out", out, "--no-progress"])
    assert code == 0, err
    assert f"threshold 0.95 -> {expected:.2f}: best F1 {f1.max():.3f}" in stdout
    assert "the ellipse calibration was measured at threshold 0.95; rerun train calibrate" in stdout
    picked = load_checkpoint(out)
    assert picked["threshold"] == expected
    source = picked["threshold_source"]
    assert (source["previous"], source["split"], source["images"]) == (0.95, "all", len(Dataset(smoke_dataset)
                                                                                       .split_ids("all")))
    assert source["f1"] == pytest.approx(f1.max()) and source["f1_previous"] == pytest.approx(f1[sweep["threshold"].index(0.95)])
    assert picked["ellipse_bias"] == calibrated_at
    assert all(torch.equal(picked["model"][k], ckpt["model"][k]) for k in ckpt["model"])
    # At the new threshold the split's F1 is the one recorded.
    again = evaluate_checkpoint(out, smoke_dataset, split="all", progress=False, threshold=picked["threshold"])
    assert again["table3"]["f1"] == pytest.approx(source["f1"])
    assert f"{expected:.2f} (best F1 {source['f1']:.3f}" in model_card(out)
    assert "re-picked by `train threshold` from 0.95" in model_card(out)
    # The exported file keeps the record and loads (the weights in half precision, the threshold exact).
    from training.checkpoint import export_checkpoint

    exported = load_checkpoint(export_checkpoint(out, tmp_path / "slim.pt"))
    assert exported["threshold"] == expected and exported["threshold_source"] == source


def test_train_threshold_refuses_a_split_without_any_true_positive(smoke_run, smoke_dataset, tmp_path, run_cli):
    """No F1 to pick by (here every label is filtered out by an absurd contrast floor): one line, nothing written."""
    from training.checkpoint import save_checkpoint
    from training.cli import app

    ckpt = load_checkpoint(smoke_run / "best.pt")
    blind = tmp_path / "blind.pt"
    config = {**ckpt["config"], "data": {**ckpt["config"]["data"], "min_label_contrast": 100.0}}
    save_checkpoint(blind, {**ckpt, "config": config})
    code, stdout, err = run_cli(app, ["threshold", "--checkpoint", blind, "--dataset", smoke_dataset, "--split",
                                      "all", "--out", tmp_path / "t.pt", "--no-progress"])
    assert code == 2 and "gives no true positive at any threshold of the sweep" in err, (stdout, err)
    assert not (tmp_path / "t.pt").exists()

