# CPU training on 256 px crops of CRESENT+-like 1024 x 1024 renders: about 90 minutes on 2 cores
# for ~5,400 steps of batch 2 (resumable: rerun with --resume after an interruption).
#   datagen dataset --config configs/cresent_plus.yaml --out runs/cplus --limit 360 --workers 2
#   train cda --config configs/train_cda_cpu.yaml --dataset runs/cplus --out runs/cda_cpu
name: cda_cpu
seed: 0
epochs: 10
batch_size: 2
loader_workers: 0
threads: 1                 # one thread: two threads sharing busy cores ran a step 10x slower
data:
  crop_px: 256
  samples_per_image: 5       # five different crops of each training image per epoch
  max_val_images: 16         # whole 1024 px validation images, evenly over the split
model:
  pretrained: true
optim:
  lr: 0.01
  momentum: 0.9
  weight_decay: 0.0005
  warmup_iters: 150
  schedule: cosine
  clip_grad_norm: 10.0
eval:
  log_images: 2
