"""Tiled detection: the tiles cover the image, each crater is kept once, ellipses go back to the input's pixels."""

from __future__ import annotations

import numpy as np
import pytest

import training.tiles as tiles
from training.tiles import (
    PYRAMID_HANDOFF_PX,
    TileSettings,
    box_iou,
    ellipse_boxes,
    pyramid_window,
    suppress_duplicates,
    tile_grid,
    tile_starts,
)


def test_tiles_are_full_size_cover_the_image_and_the_last_is_aligned_with_its_edge():
    assert tile_starts(800, 1024, 128) == (0,)
    assert tile_starts(3048, 1024, 128) == (0, 896, 1792, 2024)
    with pytest.raises(ValueError):
        tile_starts(100, 64, 64)


def test_the_cores_split_the_image_without_gaps_or_overlaps():
    grid = tile_grid(3048, 2500, 1024, 128)
    rng = np.random.default_rng(0)
    points = rng.uniform([0, 0], [2500, 3048], size=(5000, 2))
    owners = np.zeros(len(points), dtype=int)
    for x0, y0, xl, xh, yl, yh in grid.cores():
        inside = (points[:, 0] >= xl) & (points[:, 0] < xh) & (points[:, 1] >= yl) & (points[:, 1] < yh)
        owners += inside
        # a core lies inside its tile, at least half the overlap from an inner edge
        assert max(xl, 0) >= x0 and min(xh, 2500) <= x0 + grid.tile_w
    assert np.all(owners == 1)


def test_box_iou_and_the_ellipse_boxes_of_circles_and_a_rotated_ellipse():
    boxes = ellipse_boxes(np.array([[10, 10, 5, 5, 0.3], [0, 0, 4, 2, np.pi / 2]]))
    np.testing.assert_allclose(boxes, [[5, 5, 15, 15], [-2, -4, 2, 4]], atol=1e-12)
    assert box_iou(boxes[:1], np.array([[5, 5, 15, 15], [10, 5, 20, 15]])).tolist() == [[1.0, pytest.approx(1 / 3)]]


def test_duplicates_keep_the_best_score():
    ellipses = np.array([[10, 10, 5, 5, 0], [10.5, 10, 5, 5, 0], [40, 40, 5, 5, 0]], float)
    assert suppress_duplicates(ellipses, np.array([0.7, 0.9, 0.8])).tolist() == [1, 2]


class _Seen:
    """A stand-in detector: it reports, in tile pixels, every true crater lying whole inside the tile."""

    def __init__(self, craters, offsets):
        self.craters, self.offsets = craters, offsets

    def above(self, threshold):
        return self


def test_every_crater_is_found_once_across_tiles_and_mapped_back_through_the_scale(monkeypatch):
    rng = np.random.default_rng(1)
    scale = 0.5
    accepted: list[list[float]] = []
    while len(accepted) < 300:  # craters that do not overlap (overlapping ones are merged, by design)
        x, y, a = rng.uniform(0, 4000), rng.uniform(0, 3000), rng.uniform(4, 60)
        if all(np.hypot(x - c[0], y - c[1]) > a + c[2] for c in accepted):
            accepted.append([x, y, a, 0.8 * a, 0.0])
    craters = np.array(accepted)
    image = np.zeros((3000, 4000), dtype=np.uint8)
    seen_tiles = []

    def fake_predict(model, pieces, device="cpu", min_score=None):
        piece = pieces[0]
        seen_tiles.append(piece.shape)
        return [_Seen(craters, None)]

    corners = iter(tile_grid(1500, 2000, 512, 128).cores())

    def fake_ellipses(prediction, bias=None):
        x0, y0 = next(corners)[:2]
        # the crater in the resampled image's pixels: (x + 0.5) * scale - 0.5, axes * scale
        e = prediction.craters.copy()
        e[:, :2] = (e[:, :2] + 0.5) * scale - 0.5
        e[:, 2:4] *= scale
        e[:, 0] -= x0
        e[:, 1] -= y0
        whole = ((e[:, 0] - e[:, 2] >= 0) & (e[:, 1] - e[:, 2] >= 0)
                 & (e[:, 0] + e[:, 2] < 512) & (e[:, 1] + e[:, 2] < 512))
        return e[whole], np.linspace(0.99, 0.5, int(whole.sum()))

    monkeypatch.setattr(tiles, "predict", fake_predict)
    monkeypatch.setattr(tiles, "prediction_to_ellipses", fake_ellipses)
    found, scores = tiles.detect_in_tiles(None, image, 0.5, tile=512, overlap=128, scale=scale)
    assert all(shape == (512, 512) for shape in seen_tiles) and len(seen_tiles) == 5 * 4  # 2000 x 1500 px
    # Every crater narrower than the overlap lies whole in the tile that owns its centre: found exactly once.
    inside = ((craters[:, 0] - craters[:, 2] >= 0) & (craters[:, 1] - craters[:, 2] >= 0)
              & (craters[:, 0] + craters[:, 2] < 3999) & (craters[:, 1] + craters[:, 2] < 2999))
    small = craters[(craters[:, 2] * scale < 64) & inside]
    assert len(small) > 250
    for crater in small:
        d = np.hypot(found[:, 0] - crater[0], found[:, 1] - crater[1])
        assert (d < 1e-6).sum() == 1
        k = int(np.argmin(d))
        np.testing.assert_allclose(found[k, 2:4], crater[2:4], rtol=1e-12)
    assert np.all(np.diff(scores) <= 0)  # merged, by descending score


def _separate_craters(rng, n: int, side: float, a_max: float) -> np.ndarray:
    """``n`` ellipses ``[x, y, a, 0.9 a, 0]`` in a ``side`` px square, a log-uniform in [3, a_max], none overlapping."""
    accepted: list[list[float]] = []
    while len(accepted) < n:
        x, y, a = rng.uniform(0, side), rng.uniform(0, side), float(np.exp(rng.uniform(np.log(3), np.log(a_max))))
        if all(np.hypot(x - c[0], y - c[1]) > 1.2 * (a + c[2]) for c in accepted):
            accepted.append([x, y, a, 0.9 * a, 0.0])
    return np.array(accepted)


def _at_scale(craters: np.ndarray, s: float) -> np.ndarray:
    """Image-pixel ellipses as seen in the image resampled by ``s`` (pixel centres at integers)."""
    e = craters.copy()
    e[:, :2] = (e[:, :2] + 0.5) * s - 0.5
    e[:, 2:4] *= s
    return e


def test_pyramid_windows_split_the_sizes_between_levels():
    h = PYRAMID_HANDOFF_PX
    assert pyramid_window(0, 1) == (0.0, np.inf)
    assert pyramid_window(0, 3) == (0.0, h) and pyramid_window(1, 3) == (h / 2, h) and pyramid_window(2, 3) == (h / 2, np.inf)
    # in the input image's pixels, the windows of levels 0, 1, 2 meet without gaps: [0, h), [h, 2h), [2h, inf)
    bounds = [(lo * 2 ** k, hi * 2 ** k) for k, (lo, hi) in enumerate(pyramid_window(k, 3) for k in range(3))]
    assert bounds == [(0.0, h), (h, 2 * h), (2 * h, np.inf)]
    assert TileSettings(levels=0).problem() == "--pyramid, 0: must be a whole number of levels in [1, 8]"
    assert TileSettings().key() == [1024, 128, 1.0] and TileSettings(levels=3).key() == [1024, 128, 1.0, 3]
    assert TileSettings(levels=2, thresholds=(0.6, 0.9), handoff_px=16.0).key() == [
        1024, 128, 1.0, 2, {"level_thresholds": [0.6, 0.9]}, {"handoff_px": 16.0}]
    assert TileSettings(levels=2, thresholds=(0.6,)).problem() == (
        "--level-thresholds, 0.6: give one threshold per pyramid level (2)")
    assert TileSettings(levels=2, thresholds=(0.6, 1.1)).problem() == "--level-thresholds, 1.1: each threshold must lie in [0, 1]"
    settings = TileSettings(levels=2, thresholds=(0.6, 0.9), handoff_px=16.0)
    assert TileSettings(*settings.as_tuple()) == settings


def test_the_command_lines_tiling_defaults_are_the_modules():
    import stella.cli as cli

    assert (cli.DEFAULT_TILE_PX, cli.DEFAULT_OVERLAP_PX) == (tiles.DEFAULT_TILE_PX, tiles.DEFAULT_OVERLAP_PX)
    assert cli.PYRAMID_HANDOFF_PX == pytest.approx(PYRAMID_HANDOFF_PX, rel=1e-15)


def test_each_pyramid_level_keeps_its_craters_at_its_own_threshold(monkeypatch):
    """A stand-in detector that sees every crater at a score of its own, above the threshold it is asked for."""
    rng = np.random.default_rng(5)
    craters = _separate_craters(rng, 80, 512, 40.0)
    score = rng.uniform(0.5, 1.0, len(craters))
    image = np.zeros((512, 512), dtype=np.uint8)
    asked = []

    def fake_predict(model, pieces, device="cpu", min_score=None):
        asked.append((pieces[0].shape[0] / 512, min_score))
        return [_Seen(craters, None)]

    def fake_ellipses(prediction, bias=None):
        s, min_score = asked[-1]
        e = _at_scale(prediction.craters, s)
        seen = score >= min_score
        order = np.argsort(-score[seen], kind="stable")
        return e[seen][order], score[seen][order]

    monkeypatch.setattr(tiles, "predict", fake_predict)
    monkeypatch.setattr(tiles, "prediction_to_ellipses", fake_ellipses)
    thresholds = (0.55, 0.8, 0.9)
    found, scores = tiles.detect_pyramid(None, image, 0.1, levels=3, level_thresholds=thresholds, handoff_px=8.0)
    assert asked[-3:] == [(1.0, 0.55), (0.5, 0.8), (0.25, 0.9)]
    # The level that owns a crater (by its size at that level, handoff 8 px) applies its own threshold.
    level = np.where(craters[:, 2] < 8.0, 0, np.where(craters[:, 2] < 16.0, 1, 2))
    kept = score >= np.asarray(thresholds)[level]
    assert 0 < kept.sum() < len(craters) and (level == 2).sum() > 5
    assert len(found) == kept.sum()
    np.testing.assert_allclose(np.sort(scores), np.sort(score[kept]), rtol=0, atol=0)
    with pytest.raises(ValueError, match="level_thresholds: 2 given for 3 pyramid levels"):
        tiles.detect_pyramid(None, image, 0.5, levels=3, level_thresholds=(0.5, 0.6))


def test_a_pyramid_finds_craters_far_larger_than_the_detector_sees_once_each(monkeypatch):
    """A stand-in detector that sees craters of 3-20 px semi-major axis only, as the network nearly does."""
    craters = _separate_craters(np.random.default_rng(2), 120, 1024, 150.0)
    image = np.zeros((1024, 1024), dtype=np.uint8)
    scale_seen = []

    def fake_predict(model, pieces, device="cpu", min_score=None):
        scale_seen.append(pieces[0].shape[0] / 1024)
        return [_Seen(craters, None)]

    def fake_ellipses(prediction, bias=None):
        s = scale_seen[-1]
        e = _at_scale(prediction.craters, s)
        seen = (e[:, 2] >= 3) & (e[:, 2] <= 20)
        return e[seen], 1.0 - 0.001 * np.arange(int(seen.sum()))

    monkeypatch.setattr(tiles, "predict", fake_predict)
    monkeypatch.setattr(tiles, "prediction_to_ellipses", fake_ellipses)
    single, _ = tiles.detect_pyramid(None, image, 0.5, levels=1)
    found, scores = tiles.detect_pyramid(None, image, 0.5, levels=4)
    assert scale_seen[-4:] == [1.0, 0.5, 0.25, 0.125]
    assert single[:, 2].max() <= 20 and (craters[:, 2] > 20).sum() > 20
    # With four levels every crater of 3-160 px is found exactly once, at its place and size.
    assert len(found) == len(craters)
    for crater in craters:
        d = np.hypot(found[:, 0] - crater[0], found[:, 1] - crater[1])
        k = int(np.argmin(d))
        assert d[k] < 1e-6 and abs(found[k, 2] - crater[2]) < 1e-9 * crater[2] + 1e-9
    assert np.all(np.diff(scores) <= 0)
