# Stage 8, heads only: configs/train_cda_cpu_moon_stage8.yaml with the backbone (blocks 0-14), the FPN and the RPN
# of stage 4 (checkpoints/cda_cpu_moon.pt) frozen, so that only the box and mask heads learn the crest-rim labels
# (docs/world.md, "Rim crests") on stage 4's features and proposals. Stages 5-8 lost real craters' proposals
# whenever the whole network trained on renders (README, "Stage 7": which part drifts); this keeps them.
#   datagen dataset --config configs/moon_train_relief.yaml --set seed=13 \
#     --set catalogue.synthetic.highland_octaves=6 --set catalogue.synthetic.crest_rims=true \
#     --out runs/moon_train_crest --limit 200 --workers 2
#   train cda --config configs/train_cda_cpu_moon_stage8_heads.yaml --dataset runs/moon_train_crest --out runs/cda_moon8h
name: cda_cpu_moon
seed: 1
epochs: 4
batch_size: 2
loader_workers: 0
threads: 1
init_checkpoint: checkpoints/cda_cpu_moon.pt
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
  frozen_blocks: 15
  frozen_parts: [fpn, rpn]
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
  lr: 0.002
  momentum: 0.9
  weight_decay: 0.0005
  warmup_iters: 50
  schedule: cosine
  clip_grad_norm: 10.0
eval:
  log_images: 2
