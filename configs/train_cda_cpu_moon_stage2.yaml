# Stage 2 of the moon-world CPU detector: fine-tuning the stage-1 network (configs/train_cda_cpu_moon.yaml)
# so that it also finds the large craters. Stage 1 emitted no detection wider than ~30 px: a render
# holds hundreds of small craters for each large one, so (1) its RPN kept the 2000 best proposals over
# all FPN levels and every one came from the stride-4/8 levels, and (2) its anchor sample hardly ever
# reached the stride-32/64 levels, whose objectness stayed untrained (0.37-0.48 on every anchor).
# Here each level keeps its 300 best proposals and adds 32 anchors per crop to the RPN sample, 40 % of
# the crops are placed around a large crater, the box and mask heads pool a large crater from the
# stride-16/32 levels (torchvision pools every box under 448 px from strides 4-8), craters of 40 px
# and more take up to half of the box head's positive samples (with uniform sampling its classifier
# learnt that a large box is background: 0.10 median score on large ground-truth boxes), and the
# contrast filter applies below 24 px only.
#   train cda --config configs/train_cda_cpu_moon_stage2.yaml --dataset runs/moon_train --out runs/cda_moon2
name: cda_cpu_moon
seed: 1
epochs: 5
batch_size: 2
loader_workers: 0
threads: 1
init_checkpoint: runs/cda_moon/stage1_best_epoch5.pt
data:
  crop_px: 320
  samples_per_image: 3
  max_val_images: 16
  min_label_contrast: 1.3
  label_contrast_below_px: 24.0
  large_crater_crop_p: 0.4
  large_crater_px: 48.0
model:
  pretrained: true
  detections_per_image: 1500
  rpn_pre_nms_top_n_test: 3000
  rpn_post_nms_top_n_test: 2000
  rpn_pre_nms_top_n_train: 3000
  rpn_post_nms_top_n_train: 2000
  box_batch_size_per_image: 512
  rpn_level_reserve: 300
  rpn_level_batch: 32
  roi_canonical_px: 56            # box and mask heads pool large craters from strides 16-32, not 4-8
  roi_large_px: 40.0              # positives of craters >= 40 px take up to half the box head's positive share
augment:
  brightness_limit: 0.4
  contrast_limit: 0.6
  brightness_contrast_p: 0.8
  hflip_p: 0.0
  vflip_p: 0.0
  dihedral_p: 1.0
  gamma_range: [0.5, 2.0]
  gamma_p: 0.5
  blur_sigma_max_px: 1.5
  blur_p: 0.3
  sharpen_alpha_max: 0.5
  sharpen_p: 0.3
  noise_std_max: 0.04
  noise_p: 0.4
  jpeg_quality_min: 40
  jpeg_p: 0.3
  scale_range: [0.5, 2.0]
  min_box_px: 5.0
optim:
  lr: 0.005
  momentum: 0.9
  weight_decay: 0.0005
  warmup_iters: 50
  schedule: cosine
  clip_grad_norm: 10.0
eval:
  log_images: 2
