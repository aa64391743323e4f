"""The named steps of ``train evaluate`` (:func:`training.evaluation.evaluate_checkpoint`) on hand-made records."""

from __future__ import annotations

import math

import numpy as np
import pytest

from training import evaluation
from training.evaluation import SIZE_BINS_PX, SOLAR_BINS_DEG


def _record(image_id, scores, matched, gt, fits=None, seconds=0.5, solar=np.nan):
    gt = np.asarray(gt, dtype=float).reshape(-1, 5)
    scores = np.asarray(scores, dtype=float)
    fits = np.full((scores.size, 5), np.nan) if fits is None else np.asarray(fits, dtype=float)
    return {"image_id": image_id, "scores": scores, "matched": np.asarray(matched, dtype=int), "gt": gt,
            "fits": fits, "n_gt": gt.shape[0], "seconds": seconds, "solar_angle_deg": solar}


def _gt(*a_px):
    return [[10.0 * k, 20.0, a, a / 2, 0.3] for k, a in enumerate(a_px)]


def test_recall_by_size_counts_the_found_craters_of_each_size_bin():
    # Ground truth a = 3, 7, 8, 15, 30, 100 px and one without an ellipse (NaN: in no bin);
    # detections: 3 px found, 7 px found, 8 px found but below the threshold, 100 px found, one false.
    gt = _gt(3, 7, 8, 15, 30, 100) + [[np.nan] * 5]
    rec = _record(0, [0.9, 0.8, 0.2, 0.7, 0.95], [0, 1, 2, 5, -1], gt)
    table = evaluation._recall_by_size([rec], 0.5)
    assert [row["a_px"] for row in table] == [[SIZE_BINS_PX[k], SIZE_BINS_PX[k + 1]] for k in range(5)]
    assert [row["ground_truth"] for row in table] == [1, 2, 1, 1, 1]
    assert [row["recall"] for row in table] == [1.0, 0.5, 0.0, 0.0, 1.0]


def test_recall_by_size_of_an_empty_bin_is_none():
    table = evaluation._recall_by_size([_record(0, [0.9], [0], _gt(30))], 0.5)
    assert [row["recall"] for row in table] == [None, None, None, 1.0, None]


def test_recall_by_contrast_counts_the_found_craters_of_each_contrast_and_size():
    # Labels: a faint 7 px crater (1.1), two plain 7 px ones (2.5, one found), a plain 30 px one (4.0, found),
    # and one without a contrast (NaN: counted apart). The faint one's detection is below the threshold.
    gt = _gt(7, 7, 7, 30, 7)
    rec = {**_record(0, [0.9, 0.8, 0.3], [1, 3, 0], gt), "contrast": np.array([1.1, 2.5, 2.5, 4.0, np.nan])}
    table = evaluation._recall_by_contrast([rec], 0.5)
    assert table["contrast_edges"] == list(evaluation.CONTRAST_BINS) and table["a_px_edges"] == list(SIZE_BINS_PX)
    i7, i30 = 1, 3  # the 5-10 px and 20-50 px rows
    j_faint, j_plain, j_plainest = 0, 3, 4  # < 1.3, 2-3, >= 3
    assert table["ground_truth"][i7][j_faint] == 1 and table["recall"][i7][j_faint] == 0.0
    assert table["ground_truth"][i7][j_plain] == 2 and table["recall"][i7][j_plain] == 0.5
    assert table["ground_truth"][i30][j_plainest] == 1 and table["recall"][i30][j_plainest] == 1.0
    assert table["recall"][0][0] is None  # an empty cell
    assert table["ground_truth_by_contrast"] == [1, 0, 0, 2, 1]
    assert table["recall_by_contrast"] == [0.0, None, None, 0.5, 1.0]
    assert table["labels_unbinned"] == 1
    line = evaluation.format_recall_by_contrast(table)
    assert line == "recall by label contrast: 0-1.3: 0.000 (1), 2-3: 0.500 (2), >= 3: 1.000 (1)"
    # Records from before the contrast (resumed chunks) give no table rather than a wrong one.
    assert evaluation._recall_by_contrast([rec, _record(1, [0.9], [0], _gt(7))], 0.5) is None


def test_f1_by_visibility_scores_the_plain_labels_and_ignores_the_detections_on_faint_ones():
    # Labels of contrast 3.5, 2.5, 1.4 and 1.1 (the last one left out of the tables by a training filter);
    # detections by score: d0 on the 3.5 label, d1 on the 1.4 label, d2 on the 1.1 label, d3 on nothing,
    # d4 on the 2.5 label but below the threshold; d5 on the 3.5 label too (a duplicate: no free label left).
    rec = {**_record(0, [0.9, 0.8, 0.7, 0.6, 0.2, 0.55], [0, 2, -1, -1, 1, -1], _gt(7, 7, 7)),
           "every_contrast": np.array([3.5, 2.5, 1.4, 1.1]),
           "pairs": np.array([[0, 0, 0.8], [1, 2, 0.7], [2, 3, 0.6], [4, 1, 0.9], [5, 0, 0.6]])}
    rows = {r["min_contrast"]: r for r in evaluation._f1_by_visibility([rec], 0.5, contrasts=(1.0, 1.3, 2.0, 3.0))}
    # Every label scored: d0, d1, d2 true; d3 and d5 false; the 2.5 label missed.
    assert (rows[1.0]["true_positives"], rows[1.0]["false_positives"], rows[1.0]["ignored_detections"]) == (3, 2, 0)
    assert rows[1.0]["labels"] == 4 and rows[1.0]["recall"] == pytest.approx(3 / 4)
    # >= 2: d1 and d2 sit on faint labels and are ignored; d0 true; d3, d5 false.
    assert (rows[2.0]["true_positives"], rows[2.0]["false_positives"], rows[2.0]["ignored_detections"]) == (1, 2, 2)
    assert rows[2.0]["precision"] == pytest.approx(1 / 3) and rows[2.0]["recall"] == pytest.approx(1 / 2)
    assert rows[2.0]["f1"] == pytest.approx(2 * (1 / 3) * (1 / 2) / (1 / 3 + 1 / 2))
    # >= 3: d5's only pair is the scored label d0 took, so it stays false.
    assert (rows[3.0]["true_positives"], rows[3.0]["false_positives"], rows[3.0]["ignored_detections"]) == (1, 2, 2)
    assert rows[1.3]["ignored_detections"] == 1  # only d2, on the 1.1 label
    line = evaluation.format_f1_by_visibility(list(rows.values()))
    assert line.startswith("F1 (P / R) on the labels of contrast >= C at any size, fainter ones ignored: 1: 0.667 ")
    # A record without the pairs (a resumed chunk from before them), or a label without a contrast: no table.
    assert evaluation._f1_by_visibility([_record(0, [0.9], [0], _gt(7))], 0.5) is None
    assert evaluation._f1_by_visibility([{**rec, "every_contrast": np.array([3.5, np.nan, 1.4, 1.1])}], 0.5) is None


def test_f1_by_visibility_rematches_from_the_pairs_as_greedy_matching_on_the_scored_labels_would():
    from training.engine import greedy_match

    rng = np.random.default_rng(11)
    for trial in range(300):
        n_det, n_gt = rng.integers(0, 9), rng.integers(0, 7)
        # IoUs on a coarse grid, so that ties (two labels of equal IoU for one detection) are common.
        iou = np.round(rng.choice([0.0, 0.0, 0.3, 0.55, 0.6, 0.7, 0.9], (n_det, n_gt)), 2)
        contrast = rng.choice([1.1, 1.5, 2.5, 3.5], n_gt)
        scores = np.sort(rng.random(n_det))[::-1]
        d, g = np.nonzero(iou > 0.5)
        rec = {**_record(0, scores, np.full(n_det, -1), np.zeros((n_gt, 5))), "every_contrast": contrast,
               "pairs": np.column_stack([d, g, iou[d, g]]).reshape(-1, 3)}
        t = 0.3
        for row in evaluation._f1_by_visibility([rec], t, contrasts=(1.3, 2.0, 3.0)):
            scored = contrast >= row["min_contrast"]
            kept = iou[scores >= t]
            matched = greedy_match(kept[:, scored], 0.5)
            on_faint = (kept[:, ~scored] > 0.5).any(axis=1)
            expected = (int((matched >= 0).sum()), int(((matched < 0) & ~on_faint).sum()),
                        int(((matched < 0) & on_faint).sum()))
            got = (row["true_positives"], row["false_positives"], row["ignored_detections"])
            assert got == expected, (trial, row["min_contrast"])
            assert row["labels"] == int(scored.sum())


def test_the_solar_angle_table_bins_images_and_leaves_out_unknown_suns():
    a = _record(0, [0.9, 0.8, 0.1], [0, -1, 1], _gt(10, 10), solar=20.0)  # 2 kept, 1 TP, 2 GT
    b = _record(1, [0.9, 0.9], [0, 1], _gt(10, 10, 10), solar=50.0)  # 2 kept, 2 TP, 3 GT
    c = _record(2, [0.6], [0], _gt(10), solar=55.0)  # 1 kept, 1 TP, 1 GT
    d = _record(3, [0.9], [0], _gt(10), solar=np.nan)  # no Sun: in no bin
    e = _record(4, [0.9], [-1], _gt(10), solar=500.0)  # beyond the last edge: the last bin
    table = evaluation._by_solar_angle([a, b, c, d, e], 0.5)
    assert [row["solar_angle_deg"] for row in table] == [[0.0, 30.0], [45.0, 60.0], [90.0, 180.0]]
    first, second, last = table
    assert first["images"] == 1 and first["precision"] == 0.5 and first["recall"] == 0.5
    assert first["f1"] == pytest.approx(0.5) and first["detections_per_image"] == 2.0
    assert first["true_positives_per_image"] == 1.0
    assert second["images"] == 2 and second["precision"] == 1.0 and second["recall"] == 0.75
    assert second["f1"] == pytest.approx(2 * 0.75 / 1.75)
    assert second["detections_per_image"] == 1.5 and second["true_positives_per_image"] == 1.5
    assert last["images"] == 1 and last["precision"] == 0.0 and last["f1"] == 0.0
    assert len(SOLAR_BINS_DEG) == 7


def test_table3_totals_over_the_images():
    a = _record(0, [0.9, 0.8, 0.1], [0, -1, 1], _gt(10, 10))
    b = _record(1, [0.9, 0.9], [0, 1], _gt(10, 10, 10, 10))
    t3 = evaluation._table3([a, b], 0.5)
    assert t3["precision"] == 0.75 and t3["recall"] == 0.5 and t3["f1"] == pytest.approx(0.6)
    assert t3["detections_per_image"] == 2.0 and t3["true_positives_per_image"] == 1.5
    assert t3["ground_truth_per_image"] == 3.0


def test_the_sweep_sets_each_records_solar_angle_and_sums_the_inference_time():
    a = _record(7, [0.9, 0.3], [0, -1], _gt(10), seconds=0.25)
    b = _record(8, [0.6], [-1], _gt(10), seconds=0.5)
    accumulator, seconds = evaluation._accumulate_sweep([a, b], {7: (1.0, 0.0, 33.0)}, (0.25, 0.5, 0.75))
    assert seconds == 0.75
    assert a["solar_angle_deg"] == 33.0 and math.isnan(b["solar_angle_deg"])
    assert accumulator.n_pred.tolist() == [3, 2, 1] and accumulator.n_tp.tolist() == [1, 1, 1]
    assert accumulator.n_gt == 2 and accumulator.n_images == 2


def test_the_true_positive_errors_and_the_ellipse_quality():
    gt = [[100.0, 50.0, 20.0, 10.0, 0.2], [10.0, 10.0, 8.0, 7.0, 0.0]]
    fits = [[103.0, 54.0, 21.0, 9.5, 0.3], [11.0, 10.0, 8.5, 7.0, 1.0], [0.0, 0.0, 5.0, 4.0, 0.0]]
    rec = _record(3, [0.9, 0.9, 0.2], [0, 1, -1], gt, fits=fits)
    ckpt = {"ellipse_bias": {"x_px": 1.0, "y_px": 0.0, "a_px": 0.0, "b_px": 0.0}}
    errors, raw = evaluation._true_positive_errors([rec], 0.5, ckpt, {3: (0.0, 1.0, 40.0)})
    # The uncorrected errors with the image's Sun and the fit's semi-major axis, then the calibrated ones (x less 1 px).
    np.testing.assert_allclose(raw, [[3.0, 4.0, 1.0, -0.5, 0.0, 1.0, 40.0, 21.0],
                                     [1.0, 0.0, 0.5, 0.0, 0.0, 1.0, 40.0, 8.5]])
    first, second = errors
    assert first[:3] == pytest.approx([math.hypot(2.0, 4.0), 1.0, -0.5]) and first[3] == pytest.approx(0.1)
    assert first[4:7] == [20.0, 2.0, 4.0]
    assert first[7:] == pytest.approx([9.5 / 21.0, 0.5])  # fit b/a, label b/a
    assert math.isnan(second[3])  # a/b = 8/7 < 1.2: no angle error
    assert second[0] == 0.0 and second[5:7] == [0.0, 0.0]
    bias = evaluation._ellipse_bias_raw(raw)
    assert bias == {"x_px": 2.0, "y_px": 2.0, "a_px": 0.75, "b_px": -0.25, "true_positives": 2}
    quality = evaluation._ellipse_quality(errors, ckpt)
    assert quality["true_positives"] == 2
    assert quality["calibration_px"] == {"x_px": 1.0, "y_px": 0.0, "a_px": 0.0, "b_px": 0.0}
    assert quality["x_error_px"] == {"median": 1.0, "p90": pytest.approx(1.8), "mean": 1.0}
    assert quality["angle_error_deg (a/b > 1.2)"]["median"] == pytest.approx(math.degrees(0.1))
    assert quality["axis_ratio_fit"]["median"] == pytest.approx((9.5 / 21.0 + 7.0 / 8.5) / 2)
    assert quality["axis_ratio_label"]["median"] == pytest.approx((0.5 + 7.0 / 8.0) / 2)
    report = {"table3": {"precision": 0.5, "recall": 0.4, "f1": 0.44, "detections_per_image": 3.0,
                         "true_positives_per_image": 2.0}, "threshold": 0.5, "threshold_source": "given",
              "images": 1, "seconds_per_image": 0.1, "ellipse_quality": quality}
    assert ("b/a %.3f against the labels' %.3f" % (quality["axis_ratio_fit"]["median"],
                                                    quality["axis_ratio_label"]["median"])
            in evaluation.format_table3(report))
    with pytest.raises(KeyError):  # a record without the samples' own matching is not read as the 0.5 one
        evaluation._true_positive_errors([rec], 0.5, ckpt, {}, matches="sampled")
    with pytest.raises(ValueError, match="matches must be 'matched' or 'sampled'"):
        evaluation._true_positive_errors([rec], 0.5, ckpt, {}, matches="sampeld")
    assert evaluation._ellipse_bias_raw([]) is None and evaluation._ellipse_quality([], ckpt) is None


def test_error_stats_ignore_non_finite_values():
    assert evaluation._error_stats(np.array([np.nan, 1.0, 3.0])) == {"median": 2.0, "p90": pytest.approx(2.8),
                                                                     "mean": 2.0}
    assert evaluation._error_stats(np.array([np.nan])) == {}
