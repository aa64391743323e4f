# The paper's CDA training (STELLA paper, sections 4.1.1 and 5.2): Mask R-CNN with a MobileNetV2
# backbone on CRESENT+-like 1024 x 1024 renders, SGD lr 0.01, momentum 0.9, weight decay 0.0005,
# 43 epochs, brightness/contrast and flip augmentation. For a GPU:
#   train cda --config configs/train_cda.yaml --dataset runs/cresent_plus --out runs/cda --device cuda
name: cda_1024
seed: 0
epochs: 43
batch_size: 4
loader_workers: 4
amp: true
data:
  crop_px: null              # whole 1024 x 1024 images
  samples_per_image: 1
  max_val_images: 200
model:
  pretrained: true
optim:
  lr: 0.01
  momentum: 0.9
  weight_decay: 0.0005
  warmup_iters: 500
  schedule: cosine
