"""The detector on images of any size and scale: overlapping tiles, merged, mapped back to the image.

Real imagery does not come as 1024 x 1024 renders: an LROC NAC strip is 5,000 x 50,000 px, a WAC
mosaic 3,048 px at 400 m/px. :func:`detect_in_tiles` runs the network on overlapping tiles of at
most ``tile`` px, so the network's memory does not grow with the image, and merges them:

1. Optional resampling by ``scale`` first (``scale < 1`` for imagery far finer than the training
   GSDs, ``> 1`` for coarser), with area averaging when shrinking.
2. Tiles start every ``tile - overlap`` px; the last one on each axis is aligned with the image's
   edge, so every tile is full size and every pixel is seen.
3. Each detection is kept by the one tile whose *core* holds its centre: the tile less half the
   overlap on every side that borders another tile. A crater narrower than the overlap therefore
   lies whole in the tile that keeps it.
4. Craters wider than the overlap can be cut by a tile edge and found in part by two tiles: a
   greedy non-maximum suppression over the merged list (IoU of the ellipses' bounding boxes >
   ``merge_iou``, by descending score) keeps the better one.
5. Ellipses go back to the input image's pixels: with pixel centres at integers (docs/conventions.md),
   ``x = (x_s + 0.5) / scale - 0.5``, axes ``/ scale``.

An image pyramid (:func:`detect_pyramid`, ``levels > 1``) runs the same at ``scale``, ``scale / 2``,
``scale / 4``, ...: the network finds craters best when their semi-major axis is a few to about ten
pixels and hardly at all beyond a few tens (``benchmarks/bench_pyramid.py``), so each level keeps
only the craters of its own size window, from :data:`PYRAMID_HANDOFF_PX` / 2 to
:data:`PYRAMID_HANDOFF_PX` px at that level (the finest level everything below, the coarsest
everything above), and the levels are merged as the tiles are. Each level can have its own
confidence threshold (``level_thresholds``): the coarser levels' detections are less precise at
one threshold (``bench_pyramid.py --sweep``), so navigation may want them stricter.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from training.data import to_unit_float
from training.inference import predict, prediction_to_ellipses

#: Tile side (px) when an image is larger than this: the training renders' size.
DEFAULT_TILE_PX = 1024
#: Overlap of neighbouring tiles (px): a crater narrower than this is seen whole by the tile that keeps it.
DEFAULT_OVERLAP_PX = 128
#: Merged detections whose bounding boxes overlap more than this are one crater (the better score kept).
MERGE_IOU = 0.5
#: Semi-major axis (px, at a pyramid level) from which a crater is left to the next coarser level.
#: Chosen on the validation split of the moon world's training renders (``benchmarks/bench_pyramid.py``):
#: the detector's F1 at full scale is best for 6-11 px and lower than at half scale from 11.3 px on,
#: and the same holds between every pair of neighbouring levels.
PYRAMID_HANDOFF_PX = 8.0 * math.sqrt(2.0)
#: A pyramid level whose image would be shorter than this (px) on a side is not run.
PYRAMID_MIN_SIDE_PX = 64


@dataclass(frozen=True)
class TileSettings:
    """How an image is cut for the detector: tile side and overlap (px, after resampling) and the resampling."""

    tile: int = DEFAULT_TILE_PX
    overlap: int = DEFAULT_OVERLAP_PX
    scale: float = 1.0
    #: Levels of the image pyramid (1: the image at ``scale`` only; :func:`detect_pyramid`).
    levels: int = 1
    #: One confidence threshold per pyramid level, finest first (empty: the run's threshold at every level).
    thresholds: tuple[float, ...] = ()
    #: Semi-major axis (px at a level) from which a crater is left to the next coarser level.
    handoff_px: float = PYRAMID_HANDOFF_PX

    def problem(self) -> str | None:
        """What is wrong with these settings, as ``flag, value: problem`` (None when they are valid).

        Returns
        -------
        problem : str or None
            The first problem, one line.
        """
        if not 64 <= self.tile <= 8192:
            return f"--tile, {self.tile!r}: must lie in [64, 8192] px"
        if not 0 <= self.overlap < self.tile:
            return f"--overlap, {self.overlap!r}: must lie in [0, --tile) px"
        if not (np.isfinite(self.scale) and 1 / 64 <= self.scale <= 16):
            return f"--scale, {self.scale!r}: must lie in [1/64, 16]"
        if not (isinstance(self.levels, int) and 1 <= self.levels <= 8):
            return f"--pyramid, {self.levels!r}: must be a whole number of levels in [1, 8]"
        if self.thresholds and len(self.thresholds) != self.levels:
            return (f"--level-thresholds, {','.join(f'{t:g}' for t in self.thresholds)}: give one threshold per "
                    f"pyramid level ({self.levels})")
        bad = [t for t in self.thresholds if not (np.isfinite(t) and 0.0 <= t <= 1.0)]
        if bad:
            return f"--level-thresholds, {bad[0]!r}: each threshold must lie in [0, 1]"
        if not (np.isfinite(self.handoff_px) and 2.0 <= self.handoff_px <= 256.0):
            return f"--handoff, {self.handoff_px!r}: must lie in [2, 256] px"
        return None

    def as_tuple(self) -> tuple:
        """These settings as plain values, for worker processes (``TileSettings(*settings.as_tuple())``)."""
        return (self.tile, self.overlap, self.scale, self.levels, tuple(float(t) for t in self.thresholds),
                float(self.handoff_px))

    def key(self) -> list:
        """What names these settings in resume keys: ``[tile, overlap, scale]``, the levels when > 1,
        then the level thresholds and the handoff size when they are set."""
        key = [self.tile, self.overlap, self.scale] + ([self.levels] if self.levels > 1 else [])
        if self.thresholds:
            key.append({"level_thresholds": [float(t) for t in self.thresholds]})
        if self.handoff_px != PYRAMID_HANDOFF_PX:
            key.append({"handoff_px": float(self.handoff_px)})
        return key


@dataclass(frozen=True)
class TileGrid:
    """Where the tiles of one image lie: their top-left corners and the core each one owns."""

    starts_x: tuple[int, ...]
    starts_y: tuple[int, ...]
    tile_w: int
    tile_h: int

    def cores(self) -> list[tuple[int, int, float, float, float, float]]:
        """``(x0, y0, core_x_lo, core_x_hi, core_y_lo, core_y_hi)`` of every tile, image pixels.

        The cores split the image without gaps or overlaps: a boundary lies half-way through the
        overlap of two neighbouring tiles.

        Returns
        -------
        cores : list of tuple of (int, int, float, float, float, float)
            One per tile, row by row; the outer bounds of the edge tiles are infinite.
        """
        def bounds(starts: tuple[int, ...], size: int) -> list[tuple[float, float]]:
            out = []
            for k, start in enumerate(starts):
                lo = -np.inf if k == 0 else 0.5 * (start + starts[k - 1] + size)
                hi = np.inf if k == len(starts) - 1 else 0.5 * (starts[k + 1] + start + size)
                out.append((lo, hi))
            return out

        xs, ys = bounds(self.starts_x, self.tile_w), bounds(self.starts_y, self.tile_h)
        return [(x0, y0, *xs[i], *ys[j]) for j, y0 in enumerate(self.starts_y) for i, x0 in enumerate(self.starts_x)]


def tile_starts(length: int, tile: int, overlap: int) -> tuple[int, ...]:
    """Start offsets of the tiles along one axis of ``length`` px.

    Parameters
    ----------
    length : int
        The image's size along the axis, px.
    tile : int
        The tile's size, px.
    overlap : int
        The overlap of neighbouring tiles, px (``0 <= overlap < tile``).

    Returns
    -------
    tuple of int
        ``(0,)`` when the image fits in one tile; else tiles every ``tile - overlap`` px, the last
        one aligned with the image's edge (so it may overlap its neighbour by more).
    """
    if tile < 1 or not 0 <= overlap < tile:
        raise ValueError(f"need tile >= 1 and 0 <= overlap < tile, got tile={tile}, overlap={overlap}")
    if length <= tile:
        return (0,)
    step = tile - overlap
    starts = list(range(0, length - tile, step))
    starts.append(length - tile)
    return tuple(sorted(set(starts)))


def tile_grid(height: int, width: int, tile: int = DEFAULT_TILE_PX, overlap: int = DEFAULT_OVERLAP_PX) -> TileGrid:
    """The tiles of an ``height`` x ``width`` image (see :func:`tile_starts`).

    Parameters
    ----------
    height, width : int
        The image's size, px.
    tile, overlap : int
        Tile side and overlap, px.

    Returns
    -------
    TileGrid
        The tiles' corners; a tile is never larger than the image.
    """
    return TileGrid(tile_starts(width, tile, overlap), tile_starts(height, tile, overlap),
                    min(tile, width), min(tile, height))


def ellipse_boxes(ellipses: np.ndarray) -> np.ndarray:
    """Axis-aligned bounding boxes of ellipses.

    Parameters
    ----------
    ellipses : numpy.ndarray of shape (N, 5)
        ``[x_px, y_px, a_px, b_px, theta_rad]``.

    Returns
    -------
    numpy.ndarray of shape (N, 4)
        ``[x_min, y_min, x_max, y_max]``, px: the centre minus and plus the half-extents
        ``sqrt(a^2 cos^2 + b^2 sin^2)`` (x) and ``sqrt(a^2 sin^2 + b^2 cos^2)`` (y).
    """
    e = np.asarray(ellipses, dtype=float).reshape(-1, 5)
    c, s = np.cos(e[:, 4]), np.sin(e[:, 4])
    half_w = np.sqrt((e[:, 2] * c) ** 2 + (e[:, 3] * s) ** 2)
    half_h = np.sqrt((e[:, 2] * s) ** 2 + (e[:, 3] * c) ** 2)
    return np.stack([e[:, 0] - half_w, e[:, 1] - half_h, e[:, 0] + half_w, e[:, 1] + half_h], axis=1)


def box_iou(boxes_a: np.ndarray, boxes_b: np.ndarray) -> np.ndarray:
    """IoU of every pair of boxes.

    Parameters
    ----------
    boxes_a : numpy.ndarray of shape (N, 4)
        ``[x_min, y_min, x_max, y_max]``.
    boxes_b : numpy.ndarray of shape (M, 4)
        The same.

    Returns
    -------
    numpy.ndarray of shape (N, M)
        Intersection over union (0 for boxes without area).
    """
    a = np.asarray(boxes_a, dtype=float).reshape(-1, 4)[:, None, :]
    b = np.asarray(boxes_b, dtype=float).reshape(-1, 4)[None, :, :]
    w = np.clip(np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0]), 0, None)
    h = np.clip(np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1]), 0, None)
    inter = w * h
    area_a = (a[..., 2] - a[..., 0]) * (a[..., 3] - a[..., 1])
    area_b = (b[..., 2] - b[..., 0]) * (b[..., 3] - b[..., 1])
    union = area_a + area_b - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, inter / union, 0.0)


def suppress_duplicates(ellipses: np.ndarray, scores: np.ndarray, iou: float = MERGE_IOU) -> np.ndarray:
    """Indices of the detections kept by greedy non-maximum suppression on their bounding boxes.

    Parameters
    ----------
    ellipses : numpy.ndarray of shape (N, 5)
        The merged detections, image pixels.
    scores : numpy.ndarray of shape (N,)
        Their confidences.
    iou : float
        A detection is dropped when its box overlaps a better-scored kept one by more than this.

    Returns
    -------
    numpy.ndarray of int
        The kept indices, by descending score.
    """
    order = np.argsort(-np.asarray(scores, dtype=float), kind="stable")
    boxes = ellipse_boxes(ellipses)
    kept: list[int] = []
    for index in order:
        if kept and box_iou(boxes[index:index + 1], boxes[kept]).max() > iou:
            continue
        kept.append(int(index))
    return np.asarray(kept, dtype=int)


def resample(image: np.ndarray, scale: float) -> np.ndarray:
    """The image resampled by ``scale`` (area averaging when shrinking, bilinear when enlarging).

    Parameters
    ----------
    image : numpy.ndarray of shape (H, W)
        Grey levels (any dtype that OpenCV resizes: uint8, uint16, float32).
    scale : float
        Output size / input size, > 0.

    Returns
    -------
    numpy.ndarray of shape (round(H * scale), round(W * scale))
        The same dtype; the image itself when ``scale`` is 1.
    """
    if not scale > 0 or not np.isfinite(scale):
        raise ValueError(f"scale must be a positive number, got {scale!r}")
    if scale == 1.0:
        return image
    height, width = image.shape
    size = (max(1, int(round(width * scale))), max(1, int(round(height * scale))))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)


@torch.no_grad()
def detect_in_tiles(model: torch.nn.Module, image: np.ndarray, threshold: float, *, bias: np.ndarray | None = None,
                    tile: int = DEFAULT_TILE_PX, overlap: int = DEFAULT_OVERLAP_PX, scale: float = 1.0,
                    device: str | torch.device = "cpu", merge_iou: float = MERGE_IOU) -> tuple[np.ndarray, np.ndarray]:
    """Detect craters in an image of any size: tiled, merged and mapped back (module docstring).

    Parameters
    ----------
    model : torch.nn.Module
        The Mask R-CNN of a ``train cda`` checkpoint (:func:`training.checkpoint.load_detector`).
    image : numpy.ndarray of shape (H, W)
        Grey levels: uint8, uint16, or float in [0, 1]. Only one tile at a time is converted to float.
    threshold : float
        Confidence threshold in [0, 1].
    bias : numpy.ndarray of shape (4,) or (5,), optional
        The checkpoint's ellipse calibration, px of the network's input (subtracted per tile).
    tile, overlap : int
        Tile side and overlap, px of the resampled image.
    scale : float
        Resampling applied before detection (output ellipses are in the input image's pixels).
    device : str or torch.device
        Where the network runs.
    merge_iou : float
        Bounding-box IoU above which two merged detections are one crater.

    Returns
    -------
    ellipses : numpy.ndarray of shape (N, 5)
        ``[x_px, y_px, a_px, b_px, theta_rad]`` in the input image's pixels, by descending score.
    scores : numpy.ndarray of shape (N,)
        Their confidences.
    """
    work = resample(image, scale)
    height, width = work.shape
    grid = tile_grid(height, width, tile, overlap)
    found, confidences = [], []
    for x0, y0, cx_lo, cx_hi, cy_lo, cy_hi in grid.cores():
        piece = to_unit_float(work[y0:y0 + grid.tile_h, x0:x0 + grid.tile_w])
        prediction = predict(model, [piece], device=device, min_score=threshold)[0]
        ellipses, scores = prediction_to_ellipses(prediction, bias)
        if not ellipses.size:
            continue
        ellipses = ellipses.copy()
        ellipses[:, 0] += x0
        ellipses[:, 1] += y0
        own = ((ellipses[:, 0] >= cx_lo) & (ellipses[:, 0] < cx_hi)
               & (ellipses[:, 1] >= cy_lo) & (ellipses[:, 1] < cy_hi))
        found.append(ellipses[own])
        confidences.append(scores[own])
    if not found:
        return np.zeros((0, 5)), np.zeros(0)
    ellipses, scores = np.concatenate(found), np.concatenate(confidences)
    if len(grid.starts_x) * len(grid.starts_y) > 1:
        keep = suppress_duplicates(ellipses, scores, merge_iou)
    else:
        keep = np.argsort(-scores, kind="stable")
    ellipses, scores = ellipses[keep], scores[keep]
    if scale != 1.0:
        ellipses[:, 0] = (ellipses[:, 0] + 0.5) / scale - 0.5
        ellipses[:, 1] = (ellipses[:, 1] + 0.5) / scale - 0.5
        ellipses[:, 2:4] /= scale
    return ellipses, scores


def pyramid_window(level: int, levels: int, handoff_px: float = PYRAMID_HANDOFF_PX) -> tuple[float, float]:
    """Semi-major axes (px at the level) that pyramid level ``level`` of ``levels`` keeps: ``[lo, hi)``.

    Parameters
    ----------
    level : int
        0 for the finest level (the image at ``scale``), ``levels - 1`` for the coarsest.
    levels : int
        Levels in all.
    handoff_px : float
        Where a crater passes to the next coarser level (:data:`PYRAMID_HANDOFF_PX`).

    Returns
    -------
    lo, hi : float
        ``handoff / 2`` to ``handoff``; 0 for the finest level, infinity for the coarsest.
    """
    lo = 0.0 if level == 0 else 0.5 * handoff_px
    hi = math.inf if level == levels - 1 else handoff_px
    return lo, hi


def detect_pyramid(model: torch.nn.Module, image: np.ndarray, threshold: float, *, levels: int = 1,
                   bias: np.ndarray | None = None, tile: int = DEFAULT_TILE_PX, overlap: int = DEFAULT_OVERLAP_PX,
                   scale: float = 1.0, device: str | torch.device = "cpu", merge_iou: float = MERGE_IOU,
                   handoff_px: float = PYRAMID_HANDOFF_PX,
                   level_thresholds: Sequence[float] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Detect craters at ``levels`` scales, each keeping its own size window, merged (module docstring).

    Level ``k`` is :func:`detect_in_tiles` at ``scale / 2**k``; it keeps the detections whose
    semi-major axis at that scale lies in :func:`pyramid_window`. Levels whose image would be
    shorter than :data:`PYRAMID_MIN_SIDE_PX` on a side are not run (the coarsest run level then keeps
    everything above its lower bound).

    Parameters
    ----------
    model : torch.nn.Module
        The Mask R-CNN of a ``train cda`` checkpoint.
    image : numpy.ndarray of shape (H, W)
        Grey levels: uint8, uint16, or float in [0, 1].
    threshold : float
        Confidence threshold in [0, 1].
    bias : numpy.ndarray of shape (4,) or (5,), optional
        The checkpoint's ellipse calibration (as :func:`detect_in_tiles`).
    tile, overlap : int
        Tile side and overlap, px of each level's resampled image.
    scale : float
        The finest level's resampling (level ``k`` is at ``scale / 2**k``).
    device : str or torch.device
        Where the network runs.
    merge_iou : float
        Bounding-box IoU above which two merged detections are one crater.
    levels : int
        Levels in all (1: :func:`detect_in_tiles` alone).
    handoff_px : float
        Semi-major axis (px at a level) from which a crater is left to the next level.
    level_thresholds : Sequence of float, optional
        One confidence threshold per level, finest first, in place of ``threshold`` (``levels`` of them).

    Returns
    -------
    ellipses : numpy.ndarray of shape (N, 5)
        ``[x_px, y_px, a_px, b_px, theta_rad]`` in the input image's pixels, by descending score.
    scores : numpy.ndarray of shape (N,)
        Their confidences.
    """
    thresholds = per_level_thresholds(threshold, levels, level_thresholds)
    finest = detect_in_tiles(model, image, thresholds[0], bias=bias, tile=tile, overlap=overlap, scale=scale,
                             device=device, merge_iou=merge_iou)
    if levels <= 1:
        return finest
    coarser = detect_coarser_levels(model, image, threshold, levels=levels, bias=bias, tile=tile, overlap=overlap,
                                    scale=scale, device=device, merge_iou=merge_iou, level_thresholds=thresholds)
    return merge_pyramid_levels([finest, *coarser], merge_iou, handoff_px, scale)


def per_level_thresholds(threshold: float, levels: int, level_thresholds: Sequence[float] | None = None) -> list[float]:
    """The confidence threshold of each pyramid level, finest first.

    Parameters
    ----------
    threshold : float
        The run's threshold: every level's when ``level_thresholds`` is not given.
    levels : int
        Levels in all.
    level_thresholds : Sequence of float, optional
        One threshold per level.

    Returns
    -------
    list of float
        ``max(levels, 1)`` thresholds.

    Raises
    ------
    ValueError
        When ``level_thresholds`` does not hold one threshold per level.
    """
    levels = max(1, int(levels))
    if level_thresholds is None or len(level_thresholds) == 0:
        return [float(threshold)] * levels
    if len(level_thresholds) != levels:
        raise ValueError(f"level_thresholds: {len(level_thresholds)} given for {levels} pyramid levels")
    return [float(t) for t in level_thresholds]


def pyramid_levels_run(height: int, width: int, scale: float, levels: int) -> list[int]:
    """The pyramid levels run on an image: 0, and each coarser level whose image is long enough.

    Parameters
    ----------
    height, width : int
        The input image's size, px.
    scale : float
        The finest level's resampling.
    levels : int
        Levels asked for.

    Returns
    -------
    list of int
        0, then each ``k < levels`` whose image (at ``scale / 2**k``) is at least
        :data:`PYRAMID_MIN_SIDE_PX` on its short side.
    """
    return [k for k in range(max(1, levels)) if k == 0 or min(height, width) * scale / 2 ** k >= PYRAMID_MIN_SIDE_PX]


def detect_coarser_levels(model: torch.nn.Module, image: np.ndarray, threshold: float, *, levels: int,
                          bias: np.ndarray | None = None, tile: int = DEFAULT_TILE_PX,
                          overlap: int = DEFAULT_OVERLAP_PX, scale: float = 1.0, device: str | torch.device = "cpu",
                          merge_iou: float = MERGE_IOU,
                          level_thresholds: Sequence[float] | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
    """Levels 1, 2, ... of the pyramid (:func:`detect_in_tiles` at ``scale / 2**k``), for a caller that
    has level 0 already (``stella evaluate`` has it from the network run its metrics come from).

    Parameters
    ----------
    model, image, threshold, bias, tile, overlap, scale, device, merge_iou : as :func:`detect_pyramid`
        The same settings as the pyramid's finest level was run with.
    levels : int
        Levels in all, level 0 included (:func:`pyramid_levels_run` says which are run).
    level_thresholds : Sequence of float, optional
        One confidence threshold per level, level 0 included (as :func:`detect_pyramid`).

    Returns
    -------
    list of (numpy.ndarray of shape (N_k, 5), numpy.ndarray of shape (N_k,))
        Ellipses (input image pixels) and scores of each coarser level run, finest first; for
        :func:`merge_pyramid_levels` after level 0.
    """
    height, width = image.shape[:2]
    thresholds = per_level_thresholds(threshold, levels, level_thresholds)
    return [detect_in_tiles(model, image, thresholds[k], bias=bias, tile=tile, overlap=overlap, scale=scale / 2 ** k,
                            device=device, merge_iou=merge_iou)
            for k in pyramid_levels_run(height, width, scale, levels)[1:]]


def merge_pyramid_levels(per_level: list[tuple[np.ndarray, np.ndarray]], merge_iou: float = MERGE_IOU,
                         handoff_px: float = PYRAMID_HANDOFF_PX, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """The pyramid's detections from each level's: the size windows, then one merge.

    Parameters
    ----------
    per_level : list of (numpy.ndarray of shape (N_k, 5), numpy.ndarray of shape (N_k,))
        Ellipses (input image pixels) and scores of levels 0, 1, ... (level k at ``scale / 2**k``).
    merge_iou : float
        Bounding-box IoU above which two detections are one crater (the better score kept).
    handoff_px : float
        Semi-major axis (px at a level) from which a crater is left to the next level.
    scale : float
        The finest level's resampling.

    Returns
    -------
    ellipses : numpy.ndarray of shape (N, 5)
        The kept ellipses, by descending score.
    scores : numpy.ndarray of shape (N,)
        Their confidences.
    """
    found, confidences = [], []
    for k, (ellipses, scores) in enumerate(per_level):
        lo, hi = pyramid_window(k, len(per_level), handoff_px)
        ellipses = np.asarray(ellipses, dtype=float).reshape(-1, 5)
        a_level = ellipses[:, 2] * scale / 2 ** k
        own = (a_level >= lo) & (a_level < hi)
        found.append(ellipses[own])
        confidences.append(np.asarray(scores, dtype=float)[own])
    ellipses, scores = np.concatenate(found), np.concatenate(confidences)
    if not len(scores):
        return np.zeros((0, 5)), np.zeros(0)
    keep = suppress_duplicates(ellipses, scores, merge_iou)
    return ellipses[keep], scores[keep]
