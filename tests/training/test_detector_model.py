"""The crater Mask R-CNN (training.model, training.inference): feature strides, no resize, >100 detections."""

from __future__ import annotations

import numpy as np
import pytest
import torch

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
