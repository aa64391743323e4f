"""The CDA metric (training.engine): one-to-one greedy matching by score at IoU > 0.5, swept over thresholds."""

from __future__ import annotations

import numpy as np
import pytest

from training.engine import SweepAccumulator, greedy_match

# Toy case, worked by hand (predictions of each image sorted by descending score):
#
# image 1: 3 ground-truth craters, 4 predictions
#   score  IoU with gt0  gt1   gt2   greedy match
#   0.9       0.7        0.6   0.1   gt0 (largest IoU)
#   0.8       0.8        0.55  0.0   gt1 (gt0 is taken; 0.55 > 0.5)
#   0.6       0.3        0.2   0.4   none (0.4 <= 0.5): false positive
#   0.3       0.0        0.0   0.9   gt2
# image 2: 1 ground-truth crater, 2 predictions
#   0.7       0.5                    none (IoU must exceed 0.5, not equal it)
#   0.2       0.6                    gt0
# image 3: 1 ground-truth crater, no prediction.
#
# Totals: 5 ground truths over 3 images.
#   threshold  detections  TP  precision  recall  F1
#   0.10       6           4   4/6        4/5     2 (2/3)(4/5) / (2/3 + 4/5) = 8/11
#   0.25       5           3   3/5        3/5     3/5
#   0.50       4           2   2/4        2/5     4/9
#   0.75       2           2   1          2/5     4/7
# Best F1 8/11 at 0.10: 6/3 = 2 detections and 4/3 true positives per image, 5/3 ground truths per image.
IMAGE_1 = (np.array([0.9, 0.8, 0.6, 0.3]),
           np.array([[0.7, 0.6, 0.1], [0.8, 0.55, 0.0], [0.3, 0.2, 0.4], [0.0, 0.0, 0.9]]))
IMAGE_2 = (np.array([0.7, 0.2]), np.array([[0.5], [0.6]]))
IMAGE_3 = (np.zeros(0), np.zeros((0, 1)))
THRESHOLDS = [0.1, 0.25, 0.5, 0.75]


def test_greedy_matching_is_one_to_one_by_score_and_needs_iou_above_half():
    assert greedy_match(IMAGE_1[1]).tolist() == [0, 1, -1, 2]
    assert greedy_match(IMAGE_2[1]).tolist() == [-1, 0]
    assert greedy_match(IMAGE_3[1]).tolist() == []
    assert greedy_match(np.zeros((2, 0))).tolist() == [-1, -1]


def test_the_f1_sweep_equals_the_hand_computed_toy_case():
    sweep = SweepAccumulator(np.array(THRESHOLDS))
    for scores, iou in (IMAGE_1, IMAGE_2, IMAGE_3):
        sweep.add(scores, greedy_match(iou) >= 0, iou.shape[1])
    table = sweep.table()
    assert table["detections"] == [6, 5, 4, 2]
    assert table["true_positives"] == [4, 3, 2, 2]
    assert table["precision"] == pytest.approx([4 / 6, 3 / 5, 2 / 4, 1.0])
    assert table["recall"] == pytest.approx([4 / 5, 3 / 5, 2 / 5, 2 / 5])
    assert table["f1"] == pytest.approx([8 / 11, 3 / 5, 4 / 9, 4 / 7])
    best = sweep.best()
    assert best == pytest.approx({"threshold": 0.1, "precision": 4 / 6, "recall": 4 / 5, "f1": 8 / 11,
                                  "detections_per_image": 2.0, "true_positives_per_image": 4 / 3,
                                  "ground_truth_per_image": 5 / 3, "images": 3})


def test_a_threshold_with_no_detection_has_zero_precision_and_f1():
    sweep = SweepAccumulator(np.array([0.5, 0.95]))
    sweep.add(np.array([0.6]), np.array([True]), 2)
    table = sweep.table()
    assert table["precision"] == [1.0, 0.0] and table["recall"] == [0.5, 0.0]
    assert table["f1"] == pytest.approx([2 / 3, 0.0])


def test_tied_f1_picks_the_lowest_threshold():
    """``train cda`` and ``train threshold`` both pick by ``best``: on a tie, the lowest threshold of best F1."""
    sweep = SweepAccumulator(np.array([0.3, 0.5, 0.7]))
    # Two true positives scored 0.8 and no false one: every threshold gives P = 1, R = 1/2, F1 = 2/3.
    sweep.add(np.array([0.8, 0.8]), np.array([True, True]), 4)
    assert sweep.table()["f1"] == pytest.approx([2 / 3] * 3)
    assert sweep.best()["threshold"] == 0.3
