"""Detector inference without full-image mask pasting.

torchvision's ``MaskRCNN.forward`` pastes every 28 x 28 mask into a full-size float image: 600
detections on a 1024 x 1024 image allocate 2.5 GB and take longer than the network. Craters are
small, so each mask is resized into its own box only (:func:`local_masks`), which is all the
ellipse fit and the mask-IoU evaluation need.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch
from pycocotools import mask as mask_utils
from torchvision.models.detection import MaskRCNN

from training.data import image_to_tensor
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
        keep = self.scores >= threshold
        return Prediction(self.boxes[keep], self.scores[keep], self.mask_probs[keep], self.image_size)


@torch.no_grad()
def predict(model: MaskRCNN, images: list[np.ndarray], device: torch.device | str = "cpu") -> list[Prediction]:
    """Run the detector on float (H, W) images in [0, 1]; one :class:`Prediction` per image."""
    model.eval()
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


def local_mask(prob: np.ndarray, box: np.ndarray, image_size: tuple[int, int],
               threshold: float = 0.5) -> tuple[int, int, np.ndarray]:
    """One 28 x 28 mask resized into its box: ``(x0, y0, binary (h, w) uint8)`` in image pixels.

    The same geometry as torchvision's paste (the box is the mask's extent, pixel centres at
    +0.5 inside it), restricted to the box and clipped to the image.
    """
    height, width = image_size
    x0, y0 = int(np.floor(box[0])), int(np.floor(box[1]))
    x1, y1 = int(np.ceil(box[2])), int(np.ceil(box[3]))
    x0, y0 = max(x0, 0), max(y0, 0)
    x1, y1 = min(max(x1, x0 + 1), width), min(max(y1, y0 + 1), height)
    bw, bh = max(box[2] - box[0], 1e-3), max(box[3] - box[1], 1e-3)
    # Pixel (u, v) of the image (centre u + 0.5 in edge units) samples the mask at
    # ((u + 0.5 - box_x0) / bw * 28 - 0.5).
    us = (np.arange(x0, x1) + 0.5 - box[0]) / bw * prob.shape[1] - 0.5
    vs = (np.arange(y0, y1) + 0.5 - box[1]) / bh * prob.shape[0] - 0.5
    map_x, map_y = np.meshgrid(us.astype(np.float32), vs.astype(np.float32))
    sampled = cv2.remap(prob.astype(np.float32), map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                        borderValue=0.0)
    return x0, y0, (sampled >= threshold).astype(np.uint8)


def prediction_rles(prediction: Prediction) -> list[dict]:
    """COCO RLEs of the predicted masks (full image size), for mask IoU with pycocotools."""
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
