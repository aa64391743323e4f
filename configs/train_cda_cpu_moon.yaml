# CPU training on the moon world's multi-scale renders (configs/moon_train.yaml), for real images:
# the 8 rotations/reflections, gamma, brightness/contrast, blur, sharpening, noise, JPEG artefacts
# and scale jitter (0.5-2x) on 320 px crops, labels of craters the render does not show dropped.
# About an hour on a shared 2-core CPU (resumable: rerun with --resume).
#   datagen dataset --config configs/moon_train.yaml --out runs/moon_train --limit 220 --workers 2
#   train cda --config configs/train_cda_cpu_moon.yaml --dataset runs/moon_train --out runs/cda_moon
name: cda_cpu_moon
seed: 0
epochs: 7
batch_size: 2
loader_workers: 0
threads: 1
data:
  crop_px: 320
  samples_per_image: 3
  max_val_images: 16
  min_label_contrast: 1.3          # labels the render does not show (flat, degraded, high Sun) dropped
model:
  pretrained: true
  detections_per_image: 1500      # a 1024 px moon-world render holds ~850 labelled craters
  rpn_pre_nms_top_n_test: 3000
  rpn_post_nms_top_n_test: 2000
augment:
  brightness_limit: 0.4
  contrast_limit: 0.6
  brightness_contrast_p: 0.8
  hflip_p: 0.0                    # the dihedral step below holds both flips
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
  lr: 0.01
  momentum: 0.9
  weight_decay: 0.0005
  warmup_iters: 150
  schedule: cosine
  clip_grad_norm: 10.0
eval:
  log_images: 2
