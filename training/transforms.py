"""Augmentation on ``(image, masks)`` pairs (albumentations), boxes recomputed from the masks.

The paper's augmentation (section 5.2): brightness and contrast reaching very dark and very
bright images, and horizontal and vertical flips of image and masks together. Beyond it, for
detectors that must see real images: the 8 rotations/reflections, gamma, blur, sharpening, noise,
JPEG artefacts and scale jitter (:func:`scale_jitter`), each off unless configured. A flip moves every
mask with the image, so the box of each crater is recomputed from its transformed mask rather
than transformed on its own.
"""

from __future__ import annotations

import albumentations as A
import cv2
import numpy as np

from training.config import AugmentConfig


def build_augmentation(config: AugmentConfig) -> A.Compose:
    """The training augmentation; apply with :func:`augment`.

    The geometric steps (flips, the 8 rotations/reflections) move the masks with the image; the
    photometric ones change the grey levels only: the paper's brightness/contrast and flips first
    (as before, so its configs draw the same), then the 8 rotations/reflections, and gamma, blur,
    sharpening, noise and JPEG in the order a camera and an archive would apply them (the scene's
    tone, the optics, the detector noise, the compression). A step whose probability is 0 is left out.

    Parameters
    ----------
    config : training.config.AugmentConfig
        The limits and the probability of each step.

    Returns
    -------
    transform : albumentations.Compose
        The steps, in the order above.
    """
    steps = [
        A.RandomBrightnessContrast(brightness_limit=(-config.brightness_limit, config.brightness_limit),
                                   contrast_limit=(-config.contrast_limit, config.contrast_limit),
                                   p=config.brightness_contrast_p),
        A.HorizontalFlip(p=config.hflip_p),
        A.VerticalFlip(p=config.vflip_p),
        A.D4(p=config.dihedral_p),
        A.RandomGamma(gamma_limit=(100.0 * config.gamma_range[0], 100.0 * config.gamma_range[1]), p=config.gamma_p),
        A.GaussianBlur(sigma_limit=(0.3, config.blur_sigma_max_px), blur_limit=0, p=config.blur_p),
        A.Sharpen(alpha=(0.1, config.sharpen_alpha_max), lightness=(1.0, 1.0), p=config.sharpen_p),
        A.GaussNoise(std_range=(0.0, config.noise_std_max), p=config.noise_p),
        A.ImageCompression(quality_range=(config.jpeg_quality_min, 95), p=config.jpeg_p),
    ]
    return A.Compose([step for step in steps if step.p > 0])


def scale_jitter(image: np.ndarray, masks: np.ndarray, size_px: int) -> tuple[np.ndarray, np.ndarray]:
    """Resample a square crop window and its masks to ``size_px`` x ``size_px``.

    A window larger than ``size_px`` shrinks the craters (area averaging, as a coarser camera
    would see them), a smaller one enlarges them (bilinear); the masks follow by nearest
    neighbour.

    Parameters
    ----------
    image : numpy.ndarray of shape (H, W), float32
        The crop window, grey levels in [0, 1].
    masks : numpy.ndarray of shape (N, H, W), uint8
        Its craters' masks.
    size_px : int
        The output side, px.

    Returns
    -------
    image : numpy.ndarray of shape (size_px, size_px), float32
        The resampled window.
    masks : numpy.ndarray of shape (N, size_px, size_px), uint8
        The masks, resampled with it.
    """
    height, width = image.shape
    if (height, width) == (size_px, size_px):
        return image, masks
    shrink = height > size_px
    out = cv2.resize(image, (size_px, size_px), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    resized = np.zeros((masks.shape[0], size_px, size_px), dtype=np.uint8)
    for k in range(masks.shape[0]):
        resized[k] = cv2.resize(masks[k], (size_px, size_px), interpolation=cv2.INTER_NEAREST)
    return out.astype(np.float32), resized


def augment(transform: A.Compose, image: np.ndarray, masks: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Apply ``transform`` to a float32 image in [0, 1] (H, W) and its masks (N, H, W) uint8.

    ``seed`` makes the draw reproducible (the same seed gives the same augmentation), which
    makes a resumed training run equal to an uninterrupted one.

    Parameters
    ----------
    transform : albumentations.Compose
        The augmentation (:func:`build_augmentation`).
    image : numpy.ndarray of shape (H, W), float32
        Grey levels in [0, 1].
    masks : numpy.ndarray of shape (N, H, W), uint8
        The craters' binary masks, in the image's pixels.
    seed : int
        The sample's seed (:func:`training.data.sample_seed`).

    Returns
    -------
    image : numpy.ndarray of shape (H, W), float32
        The augmented image, clipped to [0, 1].
    masks : numpy.ndarray of shape (N, H, W), uint8
        The masks, flipped with it.
    """
    transform.set_random_seed(int(seed) % (2**32))
    out = transform(image=image, masks=list(masks))
    image_out = np.clip(np.asarray(out["image"], dtype=np.float32), 0.0, 1.0)
    masks_out = np.stack(out["masks"]).astype(np.uint8) if len(out["masks"]) else masks[:0].copy()
    return image_out, masks_out


def boxes_from_masks(masks: np.ndarray) -> np.ndarray:
    """Tight ``[x0, y0, x1, y1]`` boxes (N, 4) of binary masks (N, H, W), in pixel-edge units.

    The box spans the mask's pixels: a mask covering columns 3..5 gives x0 = 3, x1 = 6.

    Parameters
    ----------
    masks : numpy.ndarray of shape (N, H, W)
        Binary masks (nonzero inside).

    Returns
    -------
    boxes : numpy.ndarray of shape (N, 4), float32
        ``[x0, y0, x1, y1]`` px, pixel edges; all zeros for an empty mask.
    """
    n = masks.shape[0]
    boxes = np.zeros((n, 4), dtype=np.float32)
    for k in range(n):
        rows = np.flatnonzero(masks[k].any(axis=1))
        cols = np.flatnonzero(masks[k].any(axis=0))
        if rows.size == 0:
            continue
        boxes[k] = (cols[0], rows[0], cols[-1] + 1, rows[-1] + 1)
    return boxes
