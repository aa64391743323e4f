"""Training samples from a dataset folder: images and their COCO RLE crater masks.

The folder is read through :class:`stella.io.dataset.Dataset` (the same reader as every other
stage); masks are decoded with pycocotools. For CPU training each sample can be a random square
crop of an image (``DataConfig.crop_px``): a crater is kept when at least
``min_visible_fraction`` of its mask lies inside the crop, as ``datagen masks`` keeps a crater
when half its rim lies in the image. Images without craters are valid samples (empty targets).
Every random draw (sample order, crop, augmentation) comes from a seed derived from the run's
seed, the epoch and the sample, so a resumed run sees exactly the samples an uninterrupted one
would.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch
from pycocotools import mask as mask_utils

from stella.errors import InputError
from stella.geometry.visibility import contrast_test_applies, label_contrast, mask_patch
from stella.io.dataset import Dataset
from stella.io.png import check_image_file
from training.config import AugmentConfig, DataConfig
from training.transforms import augment, boxes_from_masks, build_augmentation, scale_jitter


def image_size(path: str | Path, data: bytes | None = None) -> tuple[int, int]:
    """``(height_px, width_px)`` of a PNG, TIFF or JPEG from its header, the file checked first.

    Parameters
    ----------
    path : str or Path
        The image file, named in every error.
    data : bytes, optional
        The file's bytes, when already read.

    Returns
    -------
    (int, int)
        Height and width, px. A PNG's structure is checked whole (every chunk's length and CRC), so
        a truncated or overwritten file is named here and never handed to libpng; an image over the
        pixel limit (:func:`stella.io.png.max_image_pixels`, ``$STELLA_MAX_IMAGE_PIXELS``) is
        refused before any decoding (:func:`stella.io.png.check_image_file`).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: image not found")
    width, height = check_image_file(path, data)
    if height < 1 or width < 1:
        raise InputError(f"{path}: size, {width}x{height} px: an empty image")
    return height, width


def read_grey_image(path: str | Path) -> np.ndarray:
    """An image as grey levels in its own bit depth: JPEG, 8/16-bit PNG or TIFF, grey, RGB or RGBA.

    The file is checked before decoding (:func:`image_size`: whole PNG structure, the pixel limit).
    NaN or infinite pixels of a float image are missing data: they are filled with the median of the
    image's finite pixels, so a no-data patch is a flat grey area (no rims in it, and no NaN spreading
    through the network's convolutions to blank every detection of the image).

    Parameters
    ----------
    path : str or pathlib.Path
        The image file.

    Returns
    -------
    image : numpy.ndarray of shape (H, W)
        uint8, uint16 or float32 grey levels (colour converted with OpenCV's ITU-R 601 weights, alpha dropped).

    Raises
    ------
    stella.errors.InputError
        For a missing, damaged or oversized file, an unsupported pixel type, or an image with no finite pixel.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: image not found")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror})") from None
    image_size(path, data)
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise InputError(f"{path}: not a readable image")
    if image.ndim == 3:
        code = {3: cv2.COLOR_BGR2GRAY, 4: cv2.COLOR_BGRA2GRAY}.get(image.shape[2])
        image = image[..., 0] if code is None else cv2.cvtColor(image, code)
    if np.issubdtype(image.dtype, np.floating):
        image = image.astype(np.float32)
        missing = ~np.isfinite(image)
        if missing.all():
            raise InputError(f"{path}: every pixel is NaN (no data)")
        if missing.any():
            image[missing] = np.median(image[~missing])
    elif image.dtype not in (np.uint8, np.uint16):
        raise InputError(f"{path}: pixel type {image.dtype} is not 8- or 16-bit greyscale")
    return image


def to_unit_float(image: np.ndarray) -> np.ndarray:
    """Grey levels as float32 in [0, 1].

    Parameters
    ----------
    image : numpy.ndarray of shape (H, W)
        uint8 or uint16 (divided by their full scale) or float (clipped to [0, 1]).

    Returns
    -------
    numpy.ndarray of shape (H, W), float32
        The grey levels in [0, 1].
    """
    if image.dtype == np.uint8:
        return image.astype(np.float32) / 255.0
    if image.dtype == np.uint16:
        return image.astype(np.float32) / 65535.0
    return np.clip(image.astype(np.float32), 0.0, 1.0)


def load_image(path: str | Path) -> np.ndarray:
    """An image file as float32 grey levels (H, W) in [0, 1] (:func:`read_grey_image`, :func:`to_unit_float`).

    Parameters
    ----------
    path : str or pathlib.Path
        The image file: JPEG, 8/16-bit or float PNG or TIFF, grey or colour.

    Returns
    -------
    image : numpy.ndarray of shape (H, W), float32
        Grey levels in [0, 1].
    """
    return to_unit_float(read_grey_image(path))


#: The files of a dataset folder that training and evaluation read (no output may replace them).
DATASET_INPUTS = ("images", "annotations.json", "split.json", "poses.parquet", "camera.json", "manifest.json",
                  "gt_ellipses.parquet", "catalogue.parquet")


def dataset_inputs(dataset_dir: str | Path, flag: str = "--dataset") -> dict[str, Path]:
    """The inputs of a dataset folder, keyed ``"<flag> <name>"``, for
    :func:`stella.io.check_output_outside_inputs` (only those present).

    Parameters
    ----------
    dataset_dir : str or pathlib.Path
        The dataset folder (a file in it: its folder).
    flag : str, default "--dataset"
        The command-line flag that named the folder, for the keys.

    Returns
    -------
    inputs : dict of str to pathlib.Path
        ``"<flag> <name>"`` to the path of each :data:`DATASET_INPUTS` entry that exists.
    """
    root = Path(dataset_dir)
    root = root.parent if root.is_file() else root
    return {f"{flag} {name}": root / name for name in DATASET_INPUTS if (root / name).exists()}


def mask_sizes(annotations: list[dict], source: str | Path) -> set[tuple[int, int]]:
    """The ``(height, width)`` of an image's RLE masks (one per annotation, all expected equal).

    Parameters
    ----------
    annotations : list of dict
        The image's COCO annotations, each with an RLE ``segmentation`` (``size = [height, width]``).
    source : str or pathlib.Path
        The annotations file, named in the error.

    Returns
    -------
    sizes : set of tuple of (int, int)
        The distinct ``(height_px, width_px)`` found.

    Raises
    ------
    stella.errors.InputError
        For a ``segmentation.size`` that is not two positive integers.
    """
    sizes = set()
    for ann in annotations:
        size = ann["segmentation"]["size"]
        if not (isinstance(size, list) and len(size) == 2 and all(isinstance(v, int) and v > 0 for v in size)):
            raise InputError(f"{source}: annotation {ann.get('id')}, field 'segmentation.size', value {size!r}: "
                             "expected [height, width] px")
        sizes.add((size[0], size[1]))
    return sizes


def check_images(dataset: Dataset, image_ids, by_image: dict[int, list[dict]]) -> None:
    """Each image is a whole PNG (or TIFF) within the pixel limit and of its masks' size.

    Run before training starts, so a bad image of the last batch of the validation split is
    named up front, before anything is written, and not after an hour of training.

    Parameters
    ----------
    dataset : stella.io.dataset.Dataset
        The dataset folder.
    image_ids : numpy.ndarray of shape (N,), int
        The ids of the images to check (any iterable of ints).
    by_image : dict of int to list of dict
        The COCO annotations by image id (:func:`annotations_by_image`).

    Raises
    ------
    stella.errors.InputError
        For the first damaged or oversized image, or one whose size differs from its masks'.
    """
    for image_id in image_ids:
        path = dataset.image_path(int(image_id))
        height, width = image_size(path)
        for mask_h, mask_w in mask_sizes(by_image.get(int(image_id), []), dataset.annotations_path):
            if (mask_h, mask_w) != (height, width):
                raise InputError(f"{path}: size {width}x{height} px, but its crater masks in "
                                 f"{dataset.annotations_path} are {mask_w}x{mask_h} px")


def image_to_tensor(image: np.ndarray) -> torch.Tensor:
    """(H, W) float image -> (3, H, W) tensor (grey replicated for the ImageNet backbone).

    Parameters
    ----------
    image : numpy.ndarray of shape (H, W), float32
        Grey levels in [0, 1].

    Returns
    -------
    tensor : torch.Tensor of shape (3, H, W)
        The grey channel repeated three times, float32.
    """
    return torch.from_numpy(np.ascontiguousarray(image)).unsqueeze(0).expand(3, -1, -1).contiguous()


def annotations_by_image(dataset: Dataset) -> dict[int, list[dict]]:
    """COCO annotations of the dataset grouped by image id (each with an RLE ``segmentation``).

    Parameters
    ----------
    dataset : stella.io.dataset.Dataset
        The dataset folder (its ``annotations.json``).

    Returns
    -------
    by_image : dict of int to list of dict
        Image id to its annotations (images without craters are absent).

    Raises
    ------
    stella.errors.InputError
        For an annotation whose ``segmentation`` is not an RLE (polygons are not supported).
    """
    by_image: dict[int, list[dict]] = {}
    path = dataset.annotations_path
    for k, ann in enumerate(dataset.annotations["annotations"]):
        seg = ann.get("segmentation")
        if not isinstance(seg, dict) or "counts" not in seg or "size" not in seg:
            raise InputError(f"{path}: annotations[{k}], field 'segmentation': expected an RLE "
                             "{size, counts} (polygons are not supported)")
        by_image.setdefault(int(ann["image_id"]), []).append(ann)
    return by_image


def decode_rle(segmentation: dict) -> np.ndarray:
    """A COCO RLE (compressed string or uncompressed list counts) -> (H, W) uint8 mask.

    Parameters
    ----------
    segmentation : dict
        ``{"size": [height, width], "counts": str or list of int}``.

    Returns
    -------
    mask : numpy.ndarray of shape (H, W), uint8
        1 inside the crater, 0 outside.
    """
    rle = segmentation
    if isinstance(rle["counts"], list):
        rle = mask_utils.frPyObjects(rle, *rle["size"])
    elif isinstance(rle["counts"], str):
        rle = {"size": rle["size"], "counts": rle["counts"].encode("ascii")}
    return mask_utils.decode(rle)


def ground_truth_rles(annotations: list[dict]) -> list[dict]:
    """The RLEs of an image's annotations in the form pycocotools' ``iou`` takes (bytes counts).

    Parameters
    ----------
    annotations : list of dict
        The image's COCO annotations, each with an RLE ``segmentation``.

    Returns
    -------
    rles : list of dict
        One ``{"size", "counts"}`` per annotation, string counts encoded to bytes (copies).
    """
    rles = []
    for ann in annotations:
        seg = dict(ann["segmentation"])
        if isinstance(seg["counts"], str):
            seg["counts"] = seg["counts"].encode("ascii")
        rles.append(seg)
    return rles


def sample_seed(seed: int, epoch: int, index: int) -> int:
    """A reproducible 63-bit seed for one sample of one epoch.

    Parameters
    ----------
    seed : int
        The run's seed.
    epoch : int
        The epoch, from 0.
    index : int
        The sample's index in the epoch.

    Returns
    -------
    seed : int
        In [0, 2**63).
    """
    return int(np.random.SeedSequence([seed, epoch, index]).generate_state(1, np.uint64)[0] >> np.uint64(1))


def is_shown(image: np.ndarray, found: tuple[int, int, np.ndarray] | None, min_contrast: float,
             below_px: float | None = None) -> bool:
    """Whether a label's crater counts as shown: a mask (:func:`mask_patch`), and either no contrast
    test (``min_contrast`` 0, or a box of at least ``below_px`` on its longer side) or a passed one.

    Parameters
    ----------
    image : numpy.ndarray of shape (H, W)
        The image.
    found : tuple or None
        :func:`mask_patch` of the label's mask.
    min_contrast : float
        :func:`label_contrast` threshold (0: none).
    below_px : float or None
        The test applies to boxes smaller than this only (None: to all).

    Returns
    -------
    bool
        Keep the label.
    """
    if found is None:
        return False
    if not contrast_test_applies(max(found[2].shape), min_contrast, below_px):
        return True
    return label_contrast(image, *found) >= min_contrast


def shown_annotations(image: np.ndarray, annotations: list[dict], min_contrast: float,
                      below_px: float | None = None) -> list[dict]:
    """The annotations whose crater the image shows (:func:`is_shown`), in their order.

    Training and validation keep these labels (``data.min_label_contrast``), and a checkpoint is
    scored on them (0, every label, for checkpoints trained without the filter).

    Parameters
    ----------
    image : numpy.ndarray of shape (H, W)
        The image.
    annotations : list of dict
        Its COCO annotations.
    min_contrast : float
        :func:`label_contrast` threshold; 0 keeps every annotation.
    below_px : float or None
        The test applies to boxes smaller than this only (``data.label_contrast_below_px``).

    Returns
    -------
    list of dict
        The kept annotations.
    """
    if min_contrast <= 0:
        return annotations
    return [ann for ann in annotations
            if is_shown(image, mask_patch(decode_rle(ann["segmentation"])), min_contrast, below_px)]


def visible_rles(image: np.ndarray, annotations: list[dict], min_contrast: float,
                 below_px: float | None = None) -> list[dict]:
    """The pycocotools RLEs (:func:`ground_truth_rles`) of :func:`shown_annotations`.

    Parameters
    ----------
    image : numpy.ndarray of shape (H, W)
        The image.
    annotations : list of dict
        Its COCO annotations.
    min_contrast : float
        The threshold (0: every annotation).
    below_px : float or None
        The test applies to boxes smaller than this only.

    Returns
    -------
    list of dict
        RLEs of the kept annotations.
    """
    return ground_truth_rles(shown_annotations(image, annotations, min_contrast, below_px))


class CraterDataset(torch.utils.data.Dataset):
    """``(image (3, H, W) float, target)`` samples of one split, in torchvision's detection format.

    ``target`` holds ``boxes`` (N, 4) float32 ``[x0, y0, x1, y1]`` px, ``labels`` (N,) int64
    (1 = crater), ``masks`` (N, H, W) uint8 and ``image_id``. Call :meth:`set_epoch` before each
    epoch so that crops and augmentation differ between epochs and repeat across runs.
    """

    def __init__(self, dataset: Dataset, split: str, data: DataConfig, augment_config: AugmentConfig | None,
                 seed: int = 0) -> None:
        self.dataset = dataset
        self.image_ids = dataset.split_ids(split)
        if self.image_ids.size == 0:
            raise InputError(f"{dataset.root / 'split.json'}: field '{split}': the split has no images")
        self.data = data
        self.seed = int(seed)
        self.epoch = 0
        self.annotations = annotations_by_image(dataset)
        self._patches: dict[int, list[tuple[int, int, np.ndarray, int]]] = {}
        self.transform = build_augmentation(augment_config) if augment_config is not None else None
        self.scale_range = (1.0, 1.0) if augment_config is None else tuple(map(float, augment_config.scale_range))
        self.min_box_px = 0.0 if augment_config is None else float(augment_config.min_box_px)

    def set_epoch(self, epoch: int) -> None:
        """Set the epoch that seeds the crops and augmentation of the samples that follow.

        Parameters
        ----------
        epoch : int
            The epoch about to run, from 0.
        """
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return int(self.image_ids.size) * self.data.samples_per_image

    def __getitem__(self, index: int) -> tuple[torch.Tensor, dict]:
        image_id = int(self.image_ids[index % self.image_ids.size])
        seed = sample_seed(self.seed, self.epoch, index)
        rng = np.random.default_rng(seed)
        path = self.dataset.image_path(image_id)
        image = load_image(path)
        height, width = image.shape
        for mask_h, mask_w in mask_sizes(self.annotations.get(image_id, []), self.dataset.annotations_path):
            if (mask_h, mask_w) != (height, width):
                raise InputError(f"{path}: size {width}x{height} px, but its crater masks in "
                                 f"{self.dataset.annotations_path} are {mask_w}x{mask_h} px")
        crop = self.data.crop_px
        window = crop
        if crop is not None and self.scale_range != (1.0, 1.0):
            # scale jitter: a window of crop / s px, resampled to crop px below (s log-uniform)
            s = float(np.exp(rng.uniform(np.log(self.scale_range[0]), np.log(self.scale_range[1]))))
            window = max(8, min(int(round(crop / s)), height, width))
        if window is not None and (window < height or window < width):
            ch, cw = min(window, height), min(window, width)
            y0 = int(rng.integers(0, height - ch + 1))
            x0 = int(rng.integers(0, width - cw + 1))
            if self.data.large_crater_crop_p > 0 and rng.random() < self.data.large_crater_crop_p:
                y0, x0 = self._around_large_crater(image_id, image, ch, cw, window / crop, rng, (y0, x0))
        else:
            y0, x0, ch, cw = 0, 0, height, width
        masks = self._crop_masks(image_id, image, x0, y0, cw, ch)
        image = image[y0:y0 + ch, x0:x0 + cw]
        if window != crop and ch == cw:
            image, masks = scale_jitter(image, masks, crop)
            ch = cw = crop
        if self.transform is not None:
            image, masks = augment(self.transform, image, masks, seed)
        boxes = boxes_from_masks(masks)
        keep = (boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])
        if self.min_box_px > 0:
            keep &= np.maximum(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]) >= self.min_box_px
        masks, boxes = masks[keep], boxes[keep]
        target = {"boxes": torch.from_numpy(boxes).reshape(-1, 4),
                  "labels": torch.ones(boxes.shape[0], dtype=torch.int64),
                  "masks": torch.from_numpy(masks).reshape(-1, ch, cw),
                  "image_id": image_id}
        return image_to_tensor(image), target

    def _mask_patches(self, image_id: int, image: np.ndarray) -> list[tuple[int, int, np.ndarray, int]]:
        """Each crater mask of an image as ``(row0, col0, patch, pixels)``: its tight patch, decoded once.

        A moon-world render holds hundreds of craters; decoding every full-size mask for every
        crop dominated a CPU step, so each image's masks are decoded on first use and kept as
        the patches their pixels span (a few MB per image). Labels below ``min_label_contrast``
        (:func:`label_contrast`, on the whole image) are left out here.
        """
        patches = self._patches.get(image_id)
        if patches is None:
            patches = []
            for ann in self.annotations.get(image_id, []):
                found = mask_patch(decode_rle(ann["segmentation"]))
                if not is_shown(image, found, self.data.min_label_contrast, self.data.label_contrast_below_px):
                    continue
                r0, c0, patch = found
                patches.append((r0, c0, patch, int(patch.sum())))
            self._patches[image_id] = patches
        return patches

    def _around_large_crater(self, image_id: int, image: np.ndarray, ch: int, cw: int, shrink: float,
                             rng: np.random.Generator, fallback: tuple[int, int]) -> tuple[int, int]:
        """A crop corner ``(y0, x0)`` whose ``ch`` x ``cw`` window holds a whole large crater.

        A crater qualifies when its longer side is at least ``large_crater_px`` once the window is
        resampled by ``1 / shrink`` and it fits the window; one is drawn at random and the window
        placed at random around it. ``fallback`` is returned when the image has none.
        """
        height, width = image.shape
        fits = [(r0, c0, patch.shape) for r0, c0, patch, _ in self._mask_patches(image_id, image)
                if max(patch.shape) >= self.data.large_crater_px * shrink
                and patch.shape[0] <= ch and patch.shape[1] <= cw]
        if not fits:
            return fallback
        r0, c0, (ph, pw) = fits[int(rng.integers(len(fits)))]
        y0 = int(rng.integers(max(0, r0 + ph - ch), min(r0, height - ch) + 1))
        x0 = int(rng.integers(max(0, c0 + pw - cw), min(c0, width - cw) + 1))
        return y0, x0

    def _crop_masks(self, image_id: int, image: np.ndarray, x0: int, y0: int, width: int,
                    height: int) -> np.ndarray:
        kept = []
        for r0, c0, patch, total in self._mask_patches(image_id, image):
            ph, pw = patch.shape
            top, left = max(r0, y0), max(c0, x0)
            bottom, right = min(r0 + ph, y0 + height), min(c0 + pw, x0 + width)
            if bottom <= top or right <= left:
                continue
            inside = patch[top - r0:bottom - r0, left - c0:right - c0]
            if inside.sum() < self.data.min_visible_fraction * total:
                continue
            mask = np.zeros((height, width), dtype=np.uint8)
            mask[top - y0:bottom - y0, left - x0:right - x0] = inside
            kept.append(mask)
        if not kept:
            return np.zeros((0, height, width), dtype=np.uint8)
        return np.stack(kept)


def collate(batch: list) -> tuple[list, list]:
    """Detection batches are lists (images may differ in size and crater count).

    Parameters
    ----------
    batch : list of tuple of (torch.Tensor, dict)
        ``(image, target)`` samples of :class:`CraterDataset`.

    Returns
    -------
    images : list of torch.Tensor
        The images, (3, H, W) each.
    targets : list of dict
        Their targets.
    """
    images, targets = zip(*batch)
    return list(images), list(targets)
