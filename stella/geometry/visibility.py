"""How plainly an image shows a labelled crater: the grey-level spread inside its mask against around it.

A label is only worth learning when the image shows its crater: a shadow, a lit wall or a bright
halo spreads the grey levels inside the crater beyond the terrain's around it, while a flat,
degraded crater under a high Sun leaves them as they are (a ratio of about 1). ``datagen masks``
records this ratio with every label of a rendered image, and training can drop labels below a
threshold (docs/world.md, "Which craters are labelled").
"""

from __future__ import annotations

import math

import numpy as np


def mask_patch(mask: np.ndarray) -> tuple[int, int, np.ndarray] | None:
    """A binary mask's tight patch: ``(row0, col0, patch)`` (uint8), or None for an empty mask.

    Parameters
    ----------
    mask : numpy.ndarray of shape (H, W)
        Nonzero inside.

    Returns
    -------
    tuple of (int, int, numpy.ndarray) or None
        The first row and column of the patch in the image, and the patch.
    """
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(mask.any(axis=0))
    return int(rows[0]), int(cols[0]), np.ascontiguousarray(mask[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1],
                                                             dtype=np.uint8)


def label_contrast(image: np.ndarray, row0: int, col0: int, patch: np.ndarray) -> float:
    """How much a crater stands out: grey-level spread inside its mask over the spread around it.

    The spreads are the 10-90 % percentile ranges of the pixels inside the mask and of those
    outside it in its bounding box grown by half its size on each side. A crater the image shows
    (a shadow, a lit wall, a bright halo) spreads its grey levels beyond the terrain's around it;
    a flat, degraded crater under a high Sun does not (about 1).

    Parameters
    ----------
    image : numpy.ndarray of shape (H, W)
        The image, grey levels.
    row0, col0 : int
        Where the patch starts in the image.
    patch : numpy.ndarray of shape (h, w)
        The crater's mask over its bounding box (nonzero inside).

    Returns
    -------
    float
        The ratio (inf when the surroundings are perfectly flat and the inside is not).
    """
    h, w = patch.shape
    pad = max(2, int(round(0.5 * max(h, w))))
    y0, x0 = max(row0 - pad, 0), max(col0 - pad, 0)
    y1, x1 = min(row0 + h + pad, image.shape[0]), min(col0 + w + pad, image.shape[1])
    window = image[y0:y1, x0:x1]
    inside = np.zeros(window.shape, dtype=bool)
    inside[row0 - y0:row0 - y0 + h, col0 - x0:col0 - x0 + w] = patch > 0
    if not inside.any() or inside.all():
        return 0.0
    lo_in, hi_in = np.percentile(window[inside], [10, 90])
    lo_out, hi_out = np.percentile(window[~inside], [10, 90])
    spread_in, spread_out = float(hi_in - lo_in), float(hi_out - lo_out)
    if spread_out <= 0:
        return math.inf if spread_in > 0 else 0.0
    return spread_in / spread_out


def contrast_test_applies(long_side_px, min_contrast: float, below_px: float | None = None) -> np.ndarray:
    """Whether a label must pass the contrast test to be kept (else it is kept as it is).

    The test applies when there is one (``min_contrast`` > 0) and the label's box is smaller than
    ``below_px`` on its longer side (None: at any size): a large crater's interior holds other
    craters and texture, so the ratio says less about it.

    Parameters
    ----------
    long_side_px : float or array_like
        The longer side of each label's mask box, px.
    min_contrast : float
        The :func:`label_contrast` threshold; 0 means no test.
    below_px : float or None, optional
        The test applies to boxes smaller than this only.

    Returns
    -------
    numpy.ndarray of bool
        The shape of ``long_side_px``.
    """
    long_side = np.asarray(long_side_px, dtype=float)
    if min_contrast <= 0:
        return np.zeros(long_side.shape, dtype=bool)
    if below_px is None:
        return np.ones(long_side.shape, dtype=bool)
    return long_side < below_px
