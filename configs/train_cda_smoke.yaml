# Seconds on a CPU: for the tests and for trying the command (datagen dataset --config configs/smoke.yaml).
name: cda_smoke
seed: 0
epochs: 1
batch_size: 2
loader_workers: 0
threads: 1
data:
  crop_px: 128
  samples_per_image: 1
  max_val_images: 2
model:
  pretrained: true
  detections_per_image: 200
  rpn_post_nms_top_n_train: 200
  rpn_post_nms_top_n_test: 300
  rpn_pre_nms_top_n_test: 600
optim:
  lr: 0.005
  warmup_iters: 2
eval:
  log_images: 1
