# @package _global_
# CI-sized run: a tiny benchmark (or any data=… given on the command line), a few steps.
#   python train.py experiment=smoke [data=hamlyn data.root=DIR]
defaults:
  - override /data: synthetic_smoke

data:
  batch_size: 2
  num_workers: 0
trainer:
  max_epochs: 2
  log_every_n_steps: 1
model:
  encoder: tiny
  panels: 2
