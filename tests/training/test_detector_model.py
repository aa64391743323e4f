"""The crater Mask R-CNN (training.model, training.inference): feature strides, no resize, >100 detections."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stella.errors import ConfigError
from training.config import ModelConfig, load_train_config
from training.inference import predict
from training.model import build_backbone, build_model, set_image_size


def test_backbone_feature_maps_have_strides_4_to_32_and_a_stride_64_pool_level():
    # Issue #12: the stock MobileNet FPN gives two stride-32 maps; ours taps strides 4, 8, 16, 32 (+ pool 64).
    backbone = build_backbone(ModelConfig(pretrained=False)).eval()
    with torch.no_grad():
        features = backbone(torch.zeros(1, 3, 256, 256))
    strides = {name: (256 // f.shape[-2], 256 // f.shape[-1]) for name, f in features.items()}
    assert strides == {"0": (4, 4), "1": (8, 8), "2": (16, 16), "3": (32, 32), "pool": (64, 64)}
    assert all(f.shape[1] == ModelConfig().fpn_channels for f in features.values())


def test_anchors_start_at_8_px_one_size_per_feature_level():
    model = build_model(ModelConfig(pretrained=False), image_size_px=256)
    assert model.rpn.anchor_generator.sizes == ((8.0,), (16.0,), (32.0,), (64.0,), (128.0,))
    assert model.roi_heads.detections_per_img == 600


@pytest.mark.parametrize("height, width", [(1024, 1024), (768, 1024)])
@pytest.mark.parametrize("training", [False, True])
def test_a_1024_px_image_is_not_resized_by_the_model_transform(height, width, training):
    # Built for 256 px crops: torchvision's stock transform would shrink a 1024 px image to 256.
    model = build_model(ModelConfig(pretrained=False), image_size_px=256).train(training)
    image = torch.rand(3, height, width)
    target = {"boxes": torch.tensor([[100.0, 200.0, 130.0, 220.0]]), "labels": torch.ones(1, dtype=torch.int64),
              "masks": torch.zeros(1, height, width, dtype=torch.uint8)}
    for _ in range(2):  # as built, then after set_image_size (what predict does)
        batch, targets = model.transform([image], [dict(target)])
        assert batch.image_sizes == [(height, width)]
        assert tuple(batch.tensors.shape[-2:]) == (height, width)
        assert targets[0]["boxes"].tolist() == [[100.0, 200.0, 130.0, 220.0]]
        set_image_size(model, height, width)


def test_a_256_px_crop_is_not_enlarged_by_a_model_built_for_1024_px():
    model = build_model(ModelConfig(pretrained=False), image_size_px=1024).train()
    batch, _ = model.transform([torch.rand(3, 256, 256)])
    assert batch.image_sizes == [(256, 256)]


@pytest.fixture(scope="module")
def random_prediction():
    """A random-weight detector (box_score_thresh=0 via the config) on a 1024 px image."""
    torch.manual_seed(0)
    config = load_train_config(None, ["model.pretrained=false", "model.box_score_thresh=0.0"])
    model = build_model(config.model, image_size_px=256)
    image = np.random.default_rng(0).random((1024, 1024), dtype=np.float32)
    return predict(model, [image])[0], model


def test_predict_keeps_a_1024_px_image_at_1024_px(random_prediction):
    prediction, model = random_prediction
    assert prediction.image_size == (1024, 1024)
    assert model.transform.min_size == (1024,) and model.transform.max_size == 1024
    # predict skips torchvision's postprocess: boxes are in the coordinates the network saw, so a
    # resize to the model's nominal 256 px would keep every box inside [0, 256].
    assert prediction.boxes[:, 2].max() > 900 and prediction.boxes[:, 3].max() > 900


def test_more_than_100_detections_come_back(random_prediction):
    prediction, _ = random_prediction
    assert len(prediction) > 100  # torchvision's default box_detections_per_img is 100
    assert prediction.mask_probs.shape == (len(prediction), 28, 28)
    assert np.all(np.diff(prediction.scores) <= 0)  # sorted by descending score


def test_predict_with_min_score_gives_the_detections_above_it_without_masking_the_rest(random_prediction):
    # The mask head runs only on boxes kept; the result is the full prediction cut at that score.
    prediction, model = random_prediction
    cut = float(np.median(prediction.scores))
    image = np.random.default_rng(0).random((1024, 1024), dtype=np.float32)
    fast = predict(model, [image], min_score=cut)[0]
    full = prediction.above(cut)
    assert 0 < len(fast) < len(prediction)
    np.testing.assert_array_equal(fast.scores, full.scores)
    np.testing.assert_array_equal(fast.boxes, full.boxes)
    np.testing.assert_allclose(fast.mask_probs, full.mask_probs, atol=1e-6)
    assert model.roi_heads.score_thresh == 0.0  # the model's own threshold is back


def _rpn_inputs(model, size=256, seed=0):
    torch.manual_seed(seed)
    images, _ = model.transform([torch.rand(3, size, size)])
    features = model.backbone(images.tensors)
    return images, features


def test_level_aware_rpn_with_its_settings_off_proposes_what_the_stock_rpn_does():
    from torchvision.models.detection.rpn import RegionProposalNetwork

    model = build_model(ModelConfig(pretrained=False), image_size_px=256).eval()
    images, features = _rpn_inputs(model)
    with torch.no_grad():
        ours, _ = model.rpn(images, features)
        stock, _ = RegionProposalNetwork.forward(model.rpn, images, features)
    assert torch.equal(ours[0], stock[0])


def test_level_reserve_keeps_the_best_proposals_of_every_level_beside_the_best_overall():
    model = build_model(ModelConfig(pretrained=False, rpn_level_reserve=5, rpn_post_nms_top_n_test=20),
                        image_size_px=256).eval()
    rpn = model.rpn
    per_level = [300, 100]
    # Level 0: 300 disjoint boxes, all more confident than level 1's 100 (so the global top 20 are all level 0).
    xy = torch.arange(400, dtype=torch.float32) * 10
    boxes = torch.stack([xy, xy, xy + 5, xy + 5], 1)[None]
    logits = torch.cat([torch.linspace(5, 3, 300), torch.linspace(1, -1, 100)])[None]
    kept, scores = rpn.filter_proposals(boxes, logits, [(5000, 5000)], per_level)
    from_level_1 = kept[0][:, 0] >= 3000
    assert kept[0].shape[0] == 25 and int(from_level_1.sum()) == 5
    assert torch.allclose(scores[0][from_level_1], torch.sigmoid(logits[0, 300:305]))
    rpn.level_reserve = 0
    stock, _ = rpn.filter_proposals(boxes, logits, [(5000, 5000)], per_level)
    assert stock[0].shape[0] == 20 and not bool((stock[0][:, 0] >= 3000).any())


def test_level_batch_trains_anchors_of_every_level():
    model = build_model(ModelConfig(pretrained=False, rpn_level_batch=16), image_size_px=256)
    rpn = model.rpn
    per_level = [1000, 40]
    labels = torch.zeros(1040)
    labels[:400] = 1.0          # level 0: many positives
    labels[1000:1003] = 1.0     # level 1: three positives, 37 negatives
    labels[1003:1010] = -1.0    # ignored anchors are never sampled
    objectness = torch.zeros(1040, 1, requires_grad=True)
    deltas = torch.zeros(1040, 4, requires_grad=True)
    loss, _ = rpn._loss(objectness, deltas, [labels], [torch.zeros(1040, 4)], per_level)
    loss.backward()
    touched = objectness.grad.flatten() != 0
    level_1 = touched[1000:]
    # The stock sample (256 of 1040 anchors) alone reaches level 1 only by chance; the level sample
    # adds all 3 positives and 13 negatives there, and never an ignored anchor.
    assert bool(level_1[:3].all()) and int(level_1[10:].sum()) >= 13 and not bool(level_1[3:10].any())
    pos, neg = rpn._sample_level(labels[1000:])
    assert int(pos.sum()) == 3 and int(neg.sum()) == 13 and not bool((pos & neg).any())


@pytest.mark.parametrize("canonical, side, level", [(224, 60.0, "0"), (56, 60.0, "2"), (56, 20.0, "0"),
                                                     (56, 30.0, "1"), (56, 120.0, "3")])
def test_roi_heads_pool_a_box_from_the_level_its_size_and_roi_canonical_px_choose(canonical, side, level):
    from torchvision.ops import roi_align

    model = build_model(ModelConfig(pretrained=False, roi_canonical_px=canonical), image_size_px=256).eval()
    torch.manual_seed(0)
    features = {name: torch.rand(1, 4, 256 // stride, 256 // stride)
                for name, stride in (("0", 4), ("1", 8), ("2", 16), ("3", 32))}
    box = torch.tensor([[100.0, 100.0, 100.0 + side, 100.0 + side]])
    pooled = model.roi_heads.box_roi_pool(features, [box], [(256, 256)])
    stride = {"0": 4, "1": 8, "2": 16, "3": 32}[level]
    expected = roi_align(features[level], [box], output_size=7, spatial_scale=1.0 / stride, sampling_ratio=2,
                         aligned=False)
    assert torch.allclose(pooled, expected)


def test_size_balanced_box_sampling_keeps_the_few_large_craters_positives():
    model = build_model(ModelConfig(pretrained=False, roi_large_px=40.0, box_batch_size_per_image=64),
                        image_size_px=256)
    heads = model.roi_heads  # 64 boxes, a quarter (16) positive
    labels = torch.cat([torch.ones(200), torch.ones(5), torch.zeros(500)]).long()
    side = torch.cat([torch.full((200,), 10.0), torch.full((5,), 80.0), torch.full((500,), 30.0)])
    keep = heads._sample(labels, side)
    assert keep.numel() == 64 and keep.unique().numel() == 64
    assert set(range(200, 205)) <= set(keep.tolist())          # every large positive (5 <= 16 / 2)
    assert int((labels[keep] == 1).sum()) == 16                  # the positive share, topped up by small ones
    many_large = torch.cat([torch.ones(30), torch.zeros(500)]).long()
    keep = heads._sample(many_large, torch.cat([torch.full((30,), 80.0), torch.full((500,), 30.0)]))
    assert int((many_large[keep] == 1).sum()) == 8               # large ones alone take half the share at most


def test_size_balanced_heads_train_like_the_stock_ones_when_off():
    model = build_model(ModelConfig(pretrained=False), image_size_px=128).train()
    assert model.roi_heads.large_px == 0.0
    image = torch.rand(3, 128, 128)
    masks = torch.zeros(1, 128, 128, dtype=torch.uint8)
    masks[0, 40:80, 40:80] = 1
    target = {"boxes": torch.tensor([[40.0, 40.0, 80.0, 80.0]]), "labels": torch.ones(1, dtype=torch.int64),
              "masks": masks}
    losses = model([image], [target])
    assert set(losses) == {"loss_classifier", "loss_box_reg", "loss_mask", "loss_objectness", "loss_rpn_box_reg"}
    assert all(torch.isfinite(v) for v in losses.values())


@pytest.mark.parametrize("pretrained", [True, False])  # frozen batch norms (ImageNet start) and plain ones
def test_folding_the_batch_norms_keeps_the_backbone_features(pretrained):
    from training.model import fold_batchnorm

    torch.manual_seed(0)
    backbone = build_backbone(ModelConfig(pretrained=pretrained), load_imagenet=False).eval()
    norms = [m for m in backbone.modules() if isinstance(m, (torch.nn.BatchNorm2d,)) or type(m).__name__ == "FrozenBatchNorm2d"]
    for norm in norms:  # statistics far from the identity, so that a wrong fold shows
        norm.weight.data.uniform_(0.5, 2.0)
        norm.bias.data.uniform_(-0.5, 0.5)
        norm.running_mean.uniform_(-0.5, 0.5)
        norm.running_var.uniform_(0.2, 3.0)
    image = torch.rand(1, 3, 128, 128)
    with torch.no_grad():
        before = backbone(image)
        assert fold_batchnorm(backbone) == len(norms) > 30
        after = backbone(image)
    assert not [m for m in backbone.modules() if m in norms]
    for name in before:
        scale = before[name].abs().max().item()
        assert torch.allclose(after[name], before[name], atol=1e-4 * scale), name


def test_folding_refuses_a_training_model():
    from training.model import fold_batchnorm

    with pytest.raises(ValueError, match="eval mode"):
        fold_batchnorm(build_backbone(ModelConfig(pretrained=False), load_imagenet=False).train())


def test_frozen_parts_leave_only_the_other_parts_to_train():
    # Heads-only fine-tuning (configs/train_cda_cpu_moon_stage8_heads.yaml): blocks, FPN and RPN frozen.
    model = build_model(ModelConfig(pretrained=True, frozen_blocks=15, frozen_parts=("fpn", "rpn")), image_size_px=256,
                        load_imagenet=False)
    trainable = {name.split(".")[0] + "." + name.split(".")[1] for name, p in model.named_parameters() if p.requires_grad}
    assert trainable == {"roi_heads.box_head", "roi_heads.box_predictor", "roi_heads.mask_head", "roi_heads.mask_predictor"}
    heads_frozen = build_model(ModelConfig(pretrained=False, frozen_parts=("box_head", "mask_head")), image_size_px=256)
    frozen = {name.split(".")[1] for name, p in heads_frozen.named_parameters() if not p.requires_grad}
    assert frozen == {"box_head", "box_predictor", "mask_head", "mask_predictor"}
    assert all(p.requires_grad for p in build_model(ModelConfig(pretrained=False), image_size_px=256).parameters())


def test_an_unknown_frozen_part_is_one_clear_error(tmp_path):
    path = tmp_path / "train.yaml"
    path.write_text("name: t\nmodel:\n  frozen_parts: [fpn, heads]\n")
    with pytest.raises(ConfigError, match=r"field 'model.frozen_parts'.*'heads' is none of"):
        load_train_config(path)
