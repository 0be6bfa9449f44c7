# @package _global_
# DAv1-B-CA (the paper): DAv1-B fine-tuned from the official checkpoint with the confidence head
# and the confidence-aware loss; 518 input, 90 epochs, AdamW lr 1e-5, OneCycleLR with 1 % linear
# warm-up, σ = 0.7.     python train.py experiment=paper model.pretrained=/path/depth_anything_vitb14.pth
defaults:
  - override /trainer: gpu

model:
  encoder: vitb
  pretrained: ???
  ch: true
  lr: 1.0e-5
  pct_start: 0.01
loss:
  cal: true
label_confidence:
  sigma: 0.7
trainer:
  max_epochs: 90
data:
  batch_size: 4
  train_transform:
    transforms:
      - {_target_: cmde.data.transforms.Resize, short_side: 518, multiple: 14}
      - {_target_: cmde.data.transforms.RandomCrop, height: 518, width: 518}
      - {_target_: cmde.data.transforms.RandomHorizontalFlip, p: 0.5}
  eval_transform:
    transforms:
      - {_target_: cmde.data.transforms.Resize, short_side: 518, multiple: 14}
