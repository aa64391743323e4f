"""The real-image benchmark's matching rules (benchmarks/bench_real.py), on boxes with known overlaps."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from bench_real import box_agreement, match_boxes  # noqa: E402


def test_a_centred_box_of_seven_tenths_the_side_fails_iou_half_and_passes_the_loose_match():
    label = np.array([[0.0, 0.0, 10.0, 10.0]])
    detection = np.array([[1.5, 1.5, 8.5, 8.5]])  # IoU 49 / 100
    score = np.array([0.9])
    assert match_boxes(detection, score, label)[0] == -1
    matched, ratio, offset = box_agreement(detection, score, label)
    assert matched[0] == 0
    assert abs(ratio[0] - 0.7) < 1e-12 and abs(offset[0]) < 1e-12


def test_the_loose_match_is_one_to_one_by_score_and_measures_the_offset():
    labels = np.array([[0.0, 0.0, 10.0, 10.0], [20.0, 0.0, 30.0, 10.0]])
    # Both detections overlap only the first label; the higher score takes it, the other is left unmatched.
    detections = np.array([[2.0, 0.0, 12.0, 10.0], [0.0, 0.0, 10.0, 12.0]])
    scores = np.array([0.4, 0.8])
    matched, ratio, offset = box_agreement(detections, scores, labels)
    assert matched.tolist() == [1, -1]
    assert abs(ratio[0] - 1.1) < 1e-12  # sides 10 and 12 over 10
    assert abs(offset[0] - 0.1) < 1e-12  # centre 1 px lower, over a side of 10
    assert np.isnan(ratio[1]) and np.isnan(offset[1])


def test_the_window_sweep_scores_each_level_only_inside_its_own_size_window():
    from bench_pyramid import window_sweep

    truth = np.array([[50.0, 50.0, 5.0, 5.0, 0.0],     # level 0's window (a < 11.3 px)
                      [150.0, 50.0, 15.0, 15.0, 0.0]])  # level 1's window (11.3-22.6 px at full scale)
    level0 = (np.array([[50.0, 50.0, 5.0, 5.0, 0.0], [150.0, 50.0, 15.0, 15.0, 0.0]]), np.array([0.9, 0.9]))
    # Level 1: the large crater at 0.6, a spurious large one at 0.95, and the small crater (outside its window).
    level1 = (np.array([[150.0, 50.0, 15.0, 15.0, 0.0], [300.0, 50.0, 15.0, 15.0, 0.0],
                        [50.0, 50.0, 5.0, 5.0, 0.0]]), np.array([0.6, 0.95, 0.99]))
    rows = window_sweep([[(*level0, truth)], [(*level1, truth)]], [0.5, 0.9])
    assert [r["labels"] for r in rows] == [1, 1]
    assert rows[0]["sweep"][0]["detections"] == 1 and rows[0]["sweep"][0]["f1"] == 1.0
    low, high = rows[1]["sweep"]
    assert low["detections"] == 2 and low["precision"] == 0.5 and low["recall"] == 1.0
    assert high["detections"] == 1 and high["precision"] == 0.0 and high["f1"] == 0.0


def test_the_label_extent_half_drop_radius_scales_with_how_tight_the_box_is_drawn():
    """A box at a crater's edge gives a half-drop radius near 1; a box 1/1.25 its size gives 1.25 times that."""
    import cv2
    from bench_label_extent import gradient_profiles, half_drop_radius

    rng = np.random.default_rng(3)
    image = np.clip(0.5 + 0.02 * rng.standard_normal((400, 400)), 0, 1).astype(np.float32)
    centres = [(x, y) for x in (80, 200, 320) for y in (80, 200, 320)]
    for x, y in centres:
        cv2.circle(image, (x, y), 16, 0.2, thickness=-1)  # a crater: a dark disc of radius 16 px
    image = cv2.GaussianBlur(image, (0, 0), 1.0)
    radii = {}
    for name, half in (("edge", 16.0), ("tight", 16.0 / 1.25)):
        boxes = np.array([[x - half, y - half, x + half, y + half] for x, y in centres])
        profiles = gradient_profiles(image, boxes)
        assert profiles.shape[0] == len(centres)
        radii[name] = half_drop_radius(profiles.mean(axis=0))[1]
    assert 0.95 <= radii["edge"] <= 1.2
    assert radii["tight"] / radii["edge"] == pytest.approx(1.25, abs=0.08)


def test_box_scale_scales_the_detections_before_scoring_and_is_recorded(monkeypatch):
    import types

    import bench_real

    # One label of 20 px and one detection of 0.7 its side at the same centre: no match at IoU 0.5, as drawn;
    # scaled by 1 / 0.7, the same detection matches.
    ellipses = np.array([[50.0, 50.0, 7.0, 7.0, 0.0]])
    monkeypatch.setattr(bench_real, "detect_pyramid", lambda *a, **k: (ellipses.copy(), np.array([0.9])))
    items = [(np.zeros((100, 100), np.uint8), np.array([[40.0, 40.0, 60.0, 60.0]]))]
    args = types.SimpleNamespace(tile=1024, overlap=128, box_scale=1.0)
    as_drawn = bench_real.score_boxes(None, items, 0.5, None, args, 1.0, 1, None, None)
    assert as_drawn["true_positives"] == 0 and as_drawn["box_scale"] == 1.0
    args.box_scale = 1.0 / 0.7
    scaled = bench_real.score_boxes(None, items, 0.5, None, args, 1.0, 1, None, None)
    assert scaled["true_positives"] == 1 and scaled["box_scale"] == pytest.approx(1.0 / 0.7)
    assert ellipses[0, 2] == 7.0  # the detector's own ellipses are left as they were


def test_the_wac_chance_recall_is_what_the_detections_find_where_the_craters_are_not():
    from bench_real import chance_recall, found_wac, turned_labels

    shape = (101, 101)  # centre (50, 50)
    labels = np.array([[80.0, 50.0, 10.0], [50.0, 20.0, 6.0]])
    np.testing.assert_allclose(turned_labels(labels, shape, 1), [[50.0, 80.0, 10.0], [80.0, 50.0, 6.0]])
    np.testing.assert_allclose(turned_labels(labels, shape, 4), labels)
    # Not square (61 rows, 101 columns: centre x 50, y 30): the half turn keeps the labels inside, and only it counts.
    wide = np.array([[90.0, 10.0, 6.0]])
    np.testing.assert_allclose(turned_labels(wide, (61, 101), 2), [[10.0, 50.0, 6.0]])
    assert chance_recall(np.array([[10.0, 50.0, 3.0, 3.0, 0.0]]), wide, (61, 101)) == 1.0
    # Detections on the two craters: every label found, and a turned label meets a detection only where it lands on
    # the other crater's (the second label turned by 90 deg lands on the first crater, the first turned by 270 deg on
    # the second; radii 5 and 3 lie within 2x of both): 1/2, 0 and 1/2 of the labels at 90, 180 and 270 deg.
    on_craters = np.array([[80.0, 50.0, 5.0, 5.0, 0.0], [50.0, 20.0, 3.0, 3.0, 0.0]])
    assert found_wac(on_craters, labels).all()
    assert chance_recall(on_craters, labels, shape) == pytest.approx(1 / 3)
    # A carpet of detections of every size finds the turned labels as often as the real ones.
    grid = np.array([[x, y, r, r, 0.0] for x in range(0, 101, 2) for y in range(0, 101, 2) for r in (3.0, 5.0)])
    assert found_wac(grid, labels).all() and chance_recall(grid, labels, shape) == 1.0


def test_the_contrast_gallery_picks_labels_of_its_size_inside_the_image_per_contrast_bin():
    from bench_cda import gallery_labels

    labels = {"a_px": [15.0, 15.0, 15.0, 30.0, 15.0, 15.0], "contrast": [1.1, 1.2, 2.5, 2.5, 2.6, 2.7],
              "x_px": [500.0, 500.0, 500.0, 500.0, 20.0, 600.0], "y_px": [500.0] * 6}
    picks = gallery_labels(labels, (0.0, 1.3, 2.0, np.inf), per_bin=2, size_px=(1024, 1024), seed=3)
    assert [p.tolist() for p in picks[:2]] == [[0, 1], []]  # the first bin's two; none in 1.3-2
    # 2-inf: row 3 is too large and row 4 too near the edge for its crop, so rows 2 and 5 remain.
    assert picks[2].tolist() == [2, 5]
    assert [p.tolist() for p in gallery_labels(labels, (0.0, 1.3, 2.0, np.inf), per_bin=1, seed=3)][2] in ([2], [5])
