"""Detector inference without full-image mask pasting.

torchvision's ``MaskRCNN.forward`` pastes every 28 x 28 mask into a full-size float image: 600
detections on a 1024 x 1024 image allocate 2.5 GB and take longer than the network. Craters are
small, so each mask is resized into its own box only (:func:`local_mask`), which is all the
ellipse fit and the mask-IoU evaluation need.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch
from pycocotools import mask as mask_utils
from torchvision.models.detection import MaskRCNN

from training.checkpoint import apply_ellipse_bias
from training.data import image_to_tensor
from training.ellipse_fit import ellipse_from_mask
from training.model import set_image_size


@dataclass(frozen=True)
class Prediction:
    """Detections of one image, sorted by descending score.

    boxes : (N, 4) ``[x0, y0, x1, y1]`` px (pixel-edge units, as torchvision).
    scores : (N,) confidence in [0, 1].
    mask_probs : (N, 28, 28) mask probabilities over each box.
    image_size : (height_px, width_px).
    """

    boxes: np.ndarray
    scores: np.ndarray
    mask_probs: np.ndarray
    image_size: tuple[int, int]

    def __len__(self) -> int:
        return int(self.scores.size)

    def above(self, threshold: float) -> "Prediction":
        """The detections whose score is at least ``threshold`` (order kept).

        Parameters
        ----------
        threshold : float
            The confidence threshold, in [0, 1].

        Returns
        -------
        prediction : Prediction
            The kept detections, same image size.
        """
        keep = self.scores >= threshold
        return Prediction(self.boxes[keep], self.scores[keep], self.mask_probs[keep], self.image_size)


@torch.no_grad()
def predict(model: MaskRCNN, images: list[np.ndarray], device: torch.device | str = "cpu",
            min_score: float | None = None) -> list[Prediction]:
    """Run the detector on float (H, W) images in [0, 1]; one :class:`Prediction` per image.

    With ``min_score``, boxes scoring below it are dropped before NMS, the per-image cap and the
    mask head, instead of after: the result is ``predict(...)[i].above(min_score)`` (NMS only lets
    a box suppress lower-scoring ones, and each mask depends on its own box alone), without the
    mask head's work on the hundreds of low-score boxes (most of its time on a crowded image).

    Parameters
    ----------
    model : torchvision.models.detection.MaskRCNN
        The detector (eval mode is set here); its transform is set to each image's size.
    images : list of numpy.ndarray of shape (H, W)
        Grey images, float32 in [0, 1]; sizes may differ.
    device : torch.device or str, default "cpu"
        Where the network runs.
    min_score : float, optional
        Keep only detections scoring at least this (None: the model's own ``box_score_thresh``).

    Returns
    -------
    predictions : list of Prediction
        One per image, detections by descending score (boxes in image pixels).
    """
    model.eval()
    stock = model.roi_heads.score_thresh
    if min_score is not None:
        model.roi_heads.score_thresh = max(float(stock), float(min_score))
    try:
        return _predict(model, images, device)
    finally:
        model.roi_heads.score_thresh = stock


def _predict(model: MaskRCNN, images: list[np.ndarray], device: torch.device | str) -> list[Prediction]:
    out = []
    for image in images:
        height, width = image.shape
        set_image_size(model, height, width)
        batch, _ = model.transform([image_to_tensor(image).to(device)])
        features = model.backbone(batch.tensors)
        proposals, _ = model.rpn(batch, features)
        detections, _ = model.roi_heads(features, proposals, batch.image_sizes)
        det = detections[0]
        scores = det["scores"].float().cpu().numpy()
        order = np.argsort(-scores, kind="stable")
        out.append(Prediction(boxes=det["boxes"].float().cpu().numpy()[order],
                              scores=scores[order],
                              mask_probs=det["masks"][:, 0].float().cpu().numpy()[order],
                              image_size=(height, width)))
    return out


#: Mask samples per pixel and axis for the ellipse fit: the 0.5 level of the mask probabilities is
#: traced on a 4x finer grid than the image's, so its outline is not rounded to whole pixels.
ELLIPSE_SUPERSAMPLE = 4
#: Names the mask -> ellipse geometry in resume keys and manifests: a change here is a new fit,
#: so detections saved by an older one are redone, not reused.
ELLIPSE_FIT = f"roi_align-inverse 0.5 level, {ELLIPSE_SUPERSAMPLE}x"


def local_mask(prob: np.ndarray, box: np.ndarray, image_size: tuple[int, int],
               threshold: float = 0.5, supersample: int = 1) -> tuple[int, int, np.ndarray]:
    """One 28 x 28 mask resampled into its box: ``(x0, y0, binary uint8 mask)``, clipped to the image.

    ``x0, y0`` is the first image pixel of the box; the mask holds ``supersample`` samples per
    pixel and axis, sample ``k`` of row or column at image coordinate ``x0 - 0.5 + (k + 0.5) /
    supersample`` (pixel centres at integers, docs/conventions.md), so ``supersample = 1`` is one
    sample per image pixel.

    The geometry is that of the mask targets the network learnt: torchvision cuts each target out
    of the ground-truth mask with ``roi_align(aligned=False)``, which reads mask pixel ``i`` at
    coordinate ``i``, so target cell ``j`` of a box ``[bx0, bx1]`` is the mask at image
    coordinate ``bx0 + (j + 0.5) (bx1 - bx0) / 28``, pixel centres at integers. Sampling the
    prediction at the inverse of that puts it back where its target came from. (Reading the box
    as pixel edges instead, as torchvision's paste does, moves every ellipse half a pixel up and
    left.)

    Parameters
    ----------
    prob : numpy.ndarray of shape (28, 28)
        The mask probabilities over the box, in [0, 1].
    box : numpy.ndarray of shape (4,)
        ``[x0, y0, x1, y1]`` px, image frame, as torchvision predicts it.
    image_size : tuple of (int, int)
        ``(height_px, width_px)`` of the image.
    threshold : float, default 0.5
        The probability at or above which a sample is inside the mask.
    supersample : int, default 1
        Samples per image pixel and axis (>= 1).

    Returns
    -------
    x0, y0 : int
        The first image pixel (column, row) the mask covers.
    mask : numpy.ndarray of shape (h * supersample, w * supersample), uint8
        1 inside, 0 outside; ``h, w`` the clipped box's size, px.

    Raises
    ------
    ValueError
        When ``supersample < 1``.
    """
    height, width = image_size
    x0, y0 = int(np.floor(box[0])), int(np.floor(box[1]))
    x1, y1 = int(np.ceil(box[2])), int(np.ceil(box[3]))
    x0, y0 = max(x0, 0), max(y0, 0)
    x1, y1 = min(max(x1, x0 + 1), width), min(max(y1, y0 + 1), height)
    bw, bh = max(box[2] - box[0], 1e-3), max(box[3] - box[1], 1e-3)
    ss = int(supersample)
    if ss < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample!r}")
    us = x0 - 0.5 + (np.arange((x1 - x0) * ss) + 0.5) / ss  # sample centres, image coordinates
    vs = y0 - 0.5 + (np.arange((y1 - y0) * ss) + 0.5) / ss
    cols = (us - box[0]) / bw * prob.shape[1] - 0.5
    rows = (vs - box[1]) / bh * prob.shape[0] - 0.5
    map_x, map_y = np.meshgrid(cols.astype(np.float32), rows.astype(np.float32))
    sampled = cv2.remap(prob.astype(np.float32), map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                        borderValue=0.0)
    return x0, y0, (sampled >= threshold).astype(np.uint8)


def predicted_ellipse(prob: np.ndarray, box: np.ndarray, image_size: tuple[int, int],
                      supersample: int = ELLIPSE_SUPERSAMPLE) -> np.ndarray | None:
    """The crater ellipse ``[x_px, y_px, a_px, b_px, theta_rad]`` of one predicted mask, or None.

    The 0.5 level of the mask probabilities on a ``supersample``-times finer grid
    (:func:`local_mask`), fitted by :func:`training.ellipse_fit.ellipse_from_mask`.

    Parameters
    ----------
    prob : numpy.ndarray of shape (28, 28)
        The mask probabilities over the box, in [0, 1].
    box : numpy.ndarray of shape (4,)
        ``[x0, y0, x1, y1]`` px, image frame.
    image_size : tuple of (int, int)
        ``(height_px, width_px)`` of the image.
    supersample : int, default ELLIPSE_SUPERSAMPLE
        Mask samples per image pixel and axis.

    Returns
    -------
    ellipse : numpy.ndarray of shape (5,) or None
        ``[x_px, y_px, a_px, b_px, theta_rad]``, image frame; None for a degenerate mask.
    """
    x0, y0, mask = local_mask(prob, box, image_size, supersample=supersample)
    return ellipse_from_mask(mask, x0, y0, supersample=supersample)


def prediction_rles(prediction: Prediction) -> list[dict]:
    """COCO RLEs of the predicted masks (full image size), for mask IoU with pycocotools.

    Parameters
    ----------
    prediction : Prediction
        One image's detections.

    Returns
    -------
    rles : list of dict
        One pycocotools RLE per detection, of the image's full size.
    """
    height, width = prediction.image_size
    rles = []
    canvas = np.zeros((height, width), dtype=np.uint8, order="F")
    for prob, box in zip(prediction.mask_probs, prediction.boxes):
        x0, y0, mask = local_mask(prob, box, prediction.image_size)
        h, w = mask.shape
        canvas[y0:y0 + h, x0:x0 + w] = mask
        rles.append(mask_utils.encode(canvas))
        canvas[y0:y0 + h, x0:x0 + w] = 0
    return rles


#: Ellipses narrower than this (px) are dropped: no crater rim fits in under a pixel.
MIN_SEMI_MINOR_PX = 1.0


def prediction_to_ellipses(prediction: Prediction, bias: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Ellipses and scores of one image's predicted masks, degenerate masks dropped.

    Parameters
    ----------
    prediction : Prediction
        The network's output for one image (masks, boxes, scores), already thresholded.
    bias : numpy.ndarray of shape (4,) or (5,), optional
        The checkpoint's ellipse calibration ``[x, y, a, b]`` px for this image, subtracted from
        each fit (:func:`training.checkpoint.apply_ellipse_bias`).

    Returns
    -------
    ellipses : numpy.ndarray of shape (N, 5)
        ``[x_px, y_px, a_px, b_px, theta_rad]``, image pixels; fits that are not finite or narrower
        than :data:`MIN_SEMI_MINOR_PX` are dropped.
    scores : numpy.ndarray of shape (N,)
        The confidence of each kept ellipse.
    """
    ellipses, scores = [], []
    for prob, box, score in zip(prediction.mask_probs, prediction.boxes, prediction.scores):
        ellipse = predicted_ellipse(prob, box, prediction.image_size)
        if ellipse is not None:
            ellipses.append(ellipse)
            scores.append(float(score))
    ellipses = np.array(ellipses, dtype=float).reshape(-1, 5)
    if bias is not None:
        ellipses = apply_ellipse_bias(ellipses, bias)  # once per image, all craters together
    keep = np.isfinite(ellipses).all(axis=1) & (ellipses[:, 3] >= MIN_SEMI_MINOR_PX)
    return ellipses[keep], np.asarray(scores, dtype=float)[keep]


def sun_in_images(poses) -> dict[int, tuple[float, float, float]]:
    """Each image's Sun as the detector's calibration needs it: ``{image_id: (ux, uy, solar_deg)}``.

    Parameters
    ----------
    poses : stella.io.readers.PoseSet
        The poses table (``R_moon_from_cam``, ``sun_moon``, optionally ``solar_angle_deg``).

    Returns
    -------
    dict of int to (float, float, float)
        ``(ux, uy)``: the unit direction towards the Sun in the image (+x right, +y down), from the
        Sun vector and the attitude (``R_moon_from_cam.T @ sun``, its x and y; NaN when the Sun is
        along the boresight); ``solar_deg``: the poses' ``solar_angle_deg`` (NaN when the table has
        none). The Sun is known from the ephemeris and the attitude from the star tracker, so a
        spacecraft has the same numbers.
    """
    sun_cam = np.einsum("nji,nj->ni", np.asarray(poses.R_moon_from_cam, float), np.asarray(poses.sun_moon, float))
    planar = np.linalg.norm(sun_cam[:, :2], axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        direction = sun_cam[:, :2] / planar[:, None]
    direction[~(planar > 1e-6)] = np.nan
    names = poses.table.column_names
    solar = (poses.table.column("solar_angle_deg").to_numpy(zero_copy_only=False).astype(float)
             if "solar_angle_deg" in names else np.full(len(poses), np.nan))
    return {int(i): (float(d[0]), float(d[1]), float(a)) for i, d, a in zip(poses.image_id, direction, solar)}
