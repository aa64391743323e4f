# Stage 2 of the moon-world CPU detector: fine-tuning the stage-1 network (configs/train_cda_cpu_moon.yaml)
# so that it also learns the large craters. Stage 1 emitted no detection with a semi-major axis above
# ~14 px, on renders as on real images: its contrast filter dropped 40-60 % of the large labels, and
# its proposal and box sampling (1000 proposals, 256 boxes per crop) were taken by the ~100-190 small
# craters of each crop. Here the filter applies below 24 px only, and the sampling is doubled.
#   train cda --config configs/train_cda_cpu_moon_stage2.yaml --dataset runs/moon_train --out runs/cda_moon2
name: cda_cpu_moon
seed: 1
epochs: 3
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
model:
  pretrained: true
  detections_per_image: 1500
  rpn_pre_nms_top_n_test: 3000
  rpn_post_nms_top_n_test: 2000
  rpn_pre_nms_top_n_train: 3000
  rpn_post_nms_top_n_train: 2000
  box_batch_size_per_image: 512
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
