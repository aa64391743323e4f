"""The report's HTML renders its Markdown, and plots that would carry no information are replaced by their reason."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stella.report import html_table, inline_markdown_to_html, plot_ablation, varies


def test_back_ticks_and_strong_spans_become_html_and_the_rest_is_escaped():
    out = inline_markdown_to_html("Dataset `runs/a<b>` with **12** images & `x`")
    assert out == "Dataset <code>runs/a&lt;b&gt;</code> with <strong>12</strong> images &amp; <code>x</code>"
    assert "`" not in html_table(["`od` rows"], [["`core-6`"]])


def test_a_constant_column_does_not_vary_and_a_changing_one_does():
    assert not varies([40.0] * 12) and not varies([40.0, np.nan, 40.0]) and not varies([])
    assert varies([20.0, 25.0]) and varies([0.0, 1e-6])


def _metrics(fraction, median):
    rows = {"core": (fraction[0], median[0])}
    rows.update({f"core-{x}": (f, m) for x, f, m in zip(range(3, 3 + len(fraction) - 1), fraction[1:], median[1:])})
    return {name: {"fraction_with_pose": f, "position_error_m": {"median": m}} for name, (f, m) in rows.items()}


def test_the_ablation_plot_is_replaced_by_its_reason_when_every_row_is_equal(tmp_path):
    same = plot_ablation(_metrics([0.986] * 4, [34.1] * 4), tmp_path / "a.png")
    assert isinstance(same, str) and "98.6 % posed" in same and "34.1 m" in same
    assert not (tmp_path / "a.png").exists()
    drawn = plot_ablation(_metrics([0.99, 0.98, 0.95, 0.90], [40.0, 38.0, 35.0, 33.0]), tmp_path / "b.png")
    assert isinstance(drawn, Path) and drawn.is_file() and drawn.stat().st_size > 1000


def test_the_contrast_table_has_a_row_per_size_with_labels_and_a_row_of_all():
    from stella.report import contrast_rows

    table = {"contrast_edges": [0.0, 1.3, 2.0, float("inf")], "a_px_edges": [0.0, 5.0, 10.0, float("inf")],
             "ground_truth": [[4, 2, 0], [0, 0, 0], [0, 1, 3]],
             "recall": [[0.25, 0.5, None], [None, None, None], [None, 1.0, 2 / 3]],
             "ground_truth_by_contrast": [4, 3, 3], "recall_by_contrast": [0.25, 2 / 3, 2 / 3]}
    header, rows = contrast_rows(table)
    assert header == ["semi-major axis / contrast", "0-1.3", "1.3-2", ">= 2"]
    assert rows == [["0-5 px", "0.25 (4)", "0.50 (2)", ""],  # the 5-10 px row has no labels: left out
                    [">= 10 px", "", "1.00 (1)", "0.67 (3)"],
                    ["all", "0.25 (4)", "0.67 (3)", "0.67 (3)"]]


def test_the_visibility_table_has_a_row_per_contrast_floor():
    from stella.report import visibility_rows

    header, rows = visibility_rows([{"min_contrast": 2.0, "labels": 120, "precision": 0.5, "recall": 0.25, "f1": 1 / 3,
                                     "ignored_detections": 7, "true_positives": 30, "false_positives": 30}])
    assert header[0] == "labels of contrast >=" and len(header) == len(rows[0])
    assert rows == [["2", "120", "0.500", "0.250", "0.333", "7"]]
