"""Augmentation (training.transforms) and training samples (training.data): flips move masks,
ellipses and boxes together; an image without craters is a valid sample that trains."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest
import torch

from datagen.masks import rasterize_ellipse
from stella.io.dataset import Dataset
from training import engine
from training.config import AugmentConfig, DataConfig, ModelConfig
from training.data import CraterDataset, collate
from training.ellipse_fit import ellipse_from_mask
from training.model import build_model
from training.transforms import augment, boxes_from_masks, build_augmentation

W, H = 64, 48
ELLIPSES = np.array([[20.3, 15.7, 9.0, 5.0, 0.4], [45.0, 30.2, 6.0, 4.0, 2.2]])


def flip_only(hflip: float, vflip: float):
    return build_augmentation(AugmentConfig(brightness_contrast_p=0.0, hflip_p=hflip, vflip_p=vflip))


def masks_and_image():
    masks = np.stack([rasterize_ellipse(e, W, H) for e in ELLIPSES]).astype(np.uint8)
    image = np.random.default_rng(0).random((H, W), dtype=np.float32)
    return image, masks


def check_mirrored(fitted: np.ndarray, unflipped: np.ndarray, truth: np.ndarray, axis: int, size: int) -> None:
    """The flipped mask's ellipse is the mirror of the unflipped one's (coordinate ``axis`` -> size - 1 - it,
    theta -> pi - theta mod pi), and the mirror of the true ellipse within the fit's accuracy."""
    def mirror(e):
        out = np.array(e, dtype=float)
        out[axis] = size - 1 - out[axis]
        out[4] = (math.pi - out[4]) % math.pi
        return out

    expected = mirror(unflipped)
    np.testing.assert_allclose(fitted[:4], expected[:4], atol=1e-6)
    assert angle_error(fitted[4], expected[4]) < 1e-6
    np.testing.assert_allclose(fitted[:4], mirror(truth)[:4], atol=0.5)
    assert angle_error(fitted[4], mirror(truth)[4]) < 0.5 / (truth[2] - truth[3])


def angle_error(theta: float, reference: float) -> float:
    return abs((theta - reference + math.pi / 2) % math.pi - math.pi / 2)


def test_hflip_moves_image_masks_and_ellipses_x_to_w_minus_1_minus_x_and_theta_to_pi_minus_theta():
    image, masks = masks_and_image()
    flipped_image, flipped = augment(flip_only(1.0, 0.0), image, masks, seed=3)
    np.testing.assert_array_equal(flipped_image, image[:, ::-1])
    np.testing.assert_array_equal(flipped, masks[:, :, ::-1])
    for k, truth in enumerate(ELLIPSES):
        check_mirrored(ellipse_from_mask(flipped[k]), ellipse_from_mask(masks[k]), truth, axis=0, size=W)


def test_vflip_moves_ellipses_y_to_h_minus_1_minus_y_and_theta_to_pi_minus_theta():
    image, masks = masks_and_image()
    flipped_image, flipped = augment(flip_only(0.0, 1.0), image, masks, seed=3)
    np.testing.assert_array_equal(flipped_image, image[::-1, :])
    for k, truth in enumerate(ELLIPSES):
        check_mirrored(ellipse_from_mask(flipped[k]), ellipse_from_mask(masks[k]), truth, axis=1, size=H)


def test_the_same_seed_gives_the_same_augmentation_and_another_seed_another():
    image, masks = masks_and_image()
    transform = build_augmentation(AugmentConfig())
    first = augment(transform, image, masks, seed=11)
    again = augment(transform, image, masks, seed=11)
    np.testing.assert_array_equal(first[0], again[0])
    np.testing.assert_array_equal(first[1], again[1])
    others = [augment(transform, image, masks, seed=s)[0] for s in range(12, 16)]
    assert any(not np.array_equal(first[0], other) for other in others)


def test_boxes_span_the_mask_pixels_in_pixel_edge_units():
    mask = np.zeros((1, 10, 12), np.uint8)
    mask[0, 2:5, 3:6] = 1  # rows 2..4, columns 3..5
    np.testing.assert_array_equal(boxes_from_masks(mask), [[3, 2, 6, 5]])


def test_a_flipped_training_sample_has_its_boxes_recomputed_from_the_flipped_masks(smoke_dataset):
    dataset = Dataset(smoke_dataset)
    plain = CraterDataset(dataset, "train", DataConfig(), None)
    flipped = CraterDataset(dataset, "train", DataConfig(),
                            AugmentConfig(brightness_contrast_p=0.0, hflip_p=1.0, vflip_p=0.0))
    image, target = plain[0]
    image_f, target_f = flipped[0]
    width = image.shape[-1]
    assert target["masks"].shape[0] > 10
    torch.testing.assert_close(image_f, image.flip(-1))
    torch.testing.assert_close(target_f["masks"], target["masks"].flip(-1))
    expected = target["boxes"][:, [2, 1, 0, 3]] * torch.tensor([-1.0, 1.0, -1.0, 1.0]) + torch.tensor(
        [width, 0.0, width, 0.0])  # x0' = W - x1, x1' = W - x0
    torch.testing.assert_close(target_f["boxes"], expected)


@pytest.fixture(scope="module")
def dataset_with_an_empty_image(smoke_dataset, tmp_path_factory):
    """A copy of the smoke dataset whose first training image has no annotations."""
    root = tmp_path_factory.mktemp("empty") / "data"
    shutil.copytree(smoke_dataset, root)
    coco = json.loads((root / "annotations.json").read_text())
    empty_id = int(json.loads((root / "split.json").read_text())["train"][0])
    coco["annotations"] = [a for a in coco["annotations"] if int(a["image_id"]) != empty_id]
    (root / "annotations.json").write_text(json.dumps(coco))
    return root, empty_id


def test_an_image_without_craters_trains_with_a_finite_loss(dataset_with_an_empty_image):
    root, empty_id = dataset_with_an_empty_image
    samples = CraterDataset(Dataset(root), "train", DataConfig(crop_px=128), AugmentConfig(), seed=0)
    assert int(samples.image_ids[0]) == empty_id
    image, target = samples[0]
    assert target["boxes"].shape == (0, 4) and target["masks"].shape == (0, 128, 128)
    assert target["labels"].shape == (0,)
    torch.manual_seed(0)
    model = build_model(ModelConfig(pretrained=False), image_size_px=128)
    before = model.roi_heads.box_predictor.cls_score.weight.detach().clone()
    optimizer = torch.optim.SGD(model.parameters(), lr=0.01, momentum=0.9)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda it: 1.0)
    losses = engine.train_one_epoch(model, optimizer, scheduler, [collate([(image, target)])],
                                    torch.device("cpu"), clip_grad_norm=10.0)
    assert all(math.isfinite(v) for v in losses.values())
    assert losses["loss_classifier"] > 0 and losses["loss_objectness"] > 0  # negatives still teach
    assert losses["loss_box_reg"] == 0.0 and losses["loss_rpn_box_reg"] == 0.0 and losses["loss_mask"] == 0.0
    assert not torch.equal(before, model.roi_heads.box_predictor.cls_score.weight)  # the step happened


# -- augmentation for real images: the 8 rotations/reflections, photometric steps, scale jitter -----------

def test_the_default_augmentation_is_the_papers_three_steps_and_the_extra_steps_join_when_asked():
    assert [type(t).__name__ for t in build_augmentation(AugmentConfig())] == [
        "RandomBrightnessContrast", "HorizontalFlip", "VerticalFlip"]
    extra = AugmentConfig(hflip_p=0.0, vflip_p=0.0, dihedral_p=1.0, gamma_p=0.5, blur_p=0.3, sharpen_p=0.3,
                          noise_p=0.4, jpeg_p=0.3)
    assert [type(t).__name__ for t in build_augmentation(extra)] == [
        "RandomBrightnessContrast", "D4", "RandomGamma", "GaussianBlur", "Sharpen", "GaussNoise",
        "ImageCompression"]


def test_the_dihedral_step_reaches_all_8_rotations_and_reflections_and_moves_the_masks_with_the_image():
    image, masks = masks_and_image()
    square, square_masks = image[:, :H], masks[:, :, :H]  # the 90 deg rotations need a square image
    transform = build_augmentation(AugmentConfig(brightness_contrast_p=0.0, hflip_p=0.0, vflip_p=0.0,
                                                 dihedral_p=1.0))
    group = {}
    for k in range(4):
        for flip in (False, True):
            g = np.rot90(square, k)
            group[(k, flip)] = g[:, ::-1] if flip else g
    seen = set()
    for seed in range(64):
        out, out_masks = augment(transform, square, square_masks, seed=seed)
        hits = [key for key, g in group.items() if np.array_equal(out, g)]
        assert len(hits) == 1, "every output is one element of the group"
        k, flip = hits[0]
        expected = np.rot90(square_masks, k, axes=(1, 2))
        np.testing.assert_array_equal(out_masks, expected[:, :, ::-1] if flip else expected)
        seen.add(hits[0])
    assert len(seen) == 8


def test_photometric_steps_change_grey_levels_only_and_keep_them_in_0_1():
    image, masks = masks_and_image()
    transform = build_augmentation(AugmentConfig(brightness_contrast_p=0.0, hflip_p=0.0, vflip_p=0.0,
                                                 gamma_range=(0.5, 2.0), gamma_p=1.0, blur_p=1.0, noise_p=1.0,
                                                 jpeg_p=1.0))
    out, out_masks = augment(transform, image, masks, seed=5)
    np.testing.assert_array_equal(out_masks, masks)
    assert out.shape == image.shape and out.min() >= 0.0 and out.max() <= 1.0
    assert np.abs(out - image).mean() > 0.01


def test_scale_jitter_resamples_a_window_and_its_masks_so_a_crater_keeps_its_place_and_scales_with_it():
    from training.transforms import scale_jitter

    size = 40
    ellipse = np.array([[20.0, 24.0, 12.0, 8.0, 0.3]])  # in an 80 px window
    masks = np.stack([rasterize_ellipse(e, 80, 80) for e in ellipse]).astype(np.uint8)
    image = masks[0].astype(np.float32)
    small, small_masks = scale_jitter(image, masks, size)
    assert small.shape == (size, size) and small_masks.shape == (1, size, size)
    fitted = ellipse_from_mask(small_masks[0])
    # Pixel centres map as x' = (x + 0.5) / 2 - 0.5 when 80 px become 40.
    np.testing.assert_allclose(fitted[:2], (ellipse[0, :2] + 0.5) / 2 - 0.5, atol=0.35)
    np.testing.assert_allclose(fitted[2:4], ellipse[0, 2:4] / 2, atol=0.5)
    big, big_masks = scale_jitter(image[:20, :20], masks[:, :20, :20], size)
    assert big.shape == (size, size) and big_masks[0].sum() > 3.5 * masks[0, :20, :20].sum()


def test_a_scale_jittered_sample_is_the_crop_size_and_its_boxes_follow_its_masks(smoke_dataset):
    dataset = Dataset(smoke_dataset)
    config = AugmentConfig(brightness_contrast_p=0.0, hflip_p=0.0, vflip_p=0.0, scale_range=(0.5, 2.0),
                           min_box_px=4.0)
    samples = CraterDataset(dataset, "train", DataConfig(crop_px=96), config, seed=0)
    sizes = []
    for index in range(6):
        image, target = samples[index]
        assert image.shape[-2:] == (96, 96) and target["masks"].shape[-2:] == (96, 96)
        boxes = target["boxes"].numpy()
        np.testing.assert_array_equal(boxes, boxes_from_masks(target["masks"].numpy()))
        if len(boxes):
            assert (np.maximum(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]) >= 4.0).all()
            sizes.append(float(np.median(boxes[:, 2] - boxes[:, 0])))
    plain = CraterDataset(dataset, "train", DataConfig(crop_px=96), None, seed=0)
    again = CraterDataset(dataset, "train", DataConfig(crop_px=96), config, seed=0)
    torch.testing.assert_close(again[0][0], samples[0][0])  # reproducible by seed
    assert len(set(np.round(sizes, 1))) > 1 and plain[0][0].shape == samples[0][0].shape


def test_scale_jitter_without_crops_and_reversed_ranges_are_refused():
    from stella.errors import ConfigError
    from training.config import load_train_config

    with pytest.raises(ConfigError, match="scale jitter needs data.crop_px"):
        load_train_config(None, ["augment.scale_range=[0.5, 2.0]"])
    with pytest.raises(ConfigError, match=r"augment.gamma_range.*lo <= hi"):
        load_train_config(None, ["augment.gamma_range=[2.0, 0.5]"])


def test_label_contrast_tells_a_crater_the_image_shows_from_one_it_does_not():
    from training.data import label_contrast, mask_patch, visible_rles

    rng = np.random.default_rng(3)
    image = (0.5 + 0.02 * rng.standard_normal((80, 80))).astype(np.float32)
    shown = rasterize_ellipse(np.array([20.0, 20.0, 8.0, 8.0, 0.0]), 80, 80)
    hidden = rasterize_ellipse(np.array([60.0, 60.0, 8.0, 8.0, 0.0]), 80, 80)
    yy, xx = np.mgrid[:80, :80]
    image[(shown > 0) & (xx < 20)] -= 0.3   # the shadowed half of a bowl
    image[(shown > 0) & (xx >= 20)] += 0.1  # its lit wall
    assert label_contrast(image, *mask_patch(shown)) > 3.0
    assert 0.6 < label_contrast(image, *mask_patch(hidden)) < 1.4
    assert mask_patch(np.zeros((5, 5), np.uint8)) is None
    from pycocotools import mask as mask_utils

    anns = [{"segmentation": {"size": [80, 80], "counts": mask_utils.encode(np.asfortranarray(m))["counts"].decode()}}
            for m in (shown, hidden)]
    assert len(visible_rles(image, anns, 1.3)) == 1 and len(visible_rles(image, anns, 0.0)) == 2


def test_a_training_sample_without_invisible_labels_keeps_only_the_craters_the_image_shows(smoke_dataset):
    from training.data import label_contrast, mask_patch

    dataset = Dataset(smoke_dataset)
    every = CraterDataset(dataset, "train", DataConfig(), None)
    shown = CraterDataset(dataset, "train", DataConfig(min_label_contrast=1.3), None)
    image, all_labels = every[0]
    _, kept = shown[0]
    grey = image[0].numpy()
    ratios = np.array([label_contrast(grey, *mask_patch(m)) for m in all_labels["masks"].numpy()])
    assert 0 < kept["masks"].shape[0] < all_labels["masks"].shape[0] or (ratios >= 1.3).all()
    assert kept["masks"].shape[0] == int((ratios >= 1.3).sum())


def test_a_checkpoint_is_scored_on_the_labels_its_training_kept():
    from pycocotools import mask as mask_utils

    from training.data import shown_annotations

    rng = np.random.default_rng(4)
    image = (0.5 + 0.02 * rng.standard_normal((60, 60))).astype(np.float32)
    shown = rasterize_ellipse(np.array([15.0, 15.0, 6.0, 6.0, 0.0]), 60, 60)
    hidden = rasterize_ellipse(np.array([44.0, 44.0, 6.0, 6.0, 0.0]), 60, 60)
    columns = np.mgrid[:60, :60][1]
    image[(shown > 0) & (columns < 15)] -= 0.3  # its shadowed half
    anns = [{"id": k, "segmentation": {"size": [60, 60],
                                       "counts": mask_utils.encode(np.asfortranarray(m))["counts"].decode()}}
            for k, m in enumerate((shown, hidden))]
    assert [a["id"] for a in shown_annotations(image, anns, 1.3)] == [0]
    assert shown_annotations(image, anns, 0.0) is anns


def test_the_contrast_test_spares_labels_at_least_below_px_across():
    from training.data import is_shown, mask_patch

    rng = np.random.default_rng(5)
    image = (0.5 + 0.02 * rng.standard_normal((120, 120))).astype(np.float32)
    small = mask_patch(rasterize_ellipse(np.array([20.0, 20.0, 6.0, 6.0, 0.0]), 120, 120))
    large = mask_patch(rasterize_ellipse(np.array([70.0, 70.0, 30.0, 30.0, 0.0]), 120, 120))
    assert not is_shown(image, small, 1.3) and not is_shown(image, large, 1.3)  # flat: neither is shown
    assert not is_shown(image, small, 1.3, below_px=24.0) and is_shown(image, large, 1.3, below_px=24.0)
    assert is_shown(image, small, 0.0) and not is_shown(image, None, 0.0)


def test_crops_placed_around_large_craters_hold_one_whole(smoke_dataset):
    from training.data import load_image

    dataset = Dataset(smoke_dataset)
    config = DataConfig(crop_px=64, samples_per_image=8, large_crater_crop_p=1.0, large_crater_px=24.0)
    large = CraterDataset(dataset, "train", config, None)
    rng = np.random.default_rng(0)
    placed = 0
    for image_id in large.image_ids:
        image = load_image(dataset.image_path(int(image_id)))
        patches = large._mask_patches(int(image_id), image)
        fits = [(r0, c0, p.shape) for r0, c0, p, _ in patches if 24 <= max(p.shape) and max(p.shape) <= 64]
        for _ in range(5):
            y0, x0 = large._around_large_crater(int(image_id), image, 64, 64, 1.0, rng, (-1, -1))
            if not fits:
                assert (y0, x0) == (-1, -1)
                continue
            placed += 1
            assert 0 <= y0 <= image.shape[0] - 64 and 0 <= x0 <= image.shape[1] - 64
            assert any(y0 <= r0 and r0 + h <= y0 + 64 and x0 <= c0 and c0 + w <= x0 + 64 for r0, c0, (h, w) in fits)
    assert placed >= 10

    def has_large(target):
        boxes = target["boxes"].numpy()
        return bool((np.maximum(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]) >= 24.0).any())

    uniform = CraterDataset(dataset, "train", DataConfig(crop_px=64, samples_per_image=8), None)
    assert sum(has_large(large[i][1]) for i in range(len(large))) > sum(
        has_large(uniform[i][1]) for i in range(len(uniform))) + 10
