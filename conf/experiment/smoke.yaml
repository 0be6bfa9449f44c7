# @package _global_
# CI-sized run: a tiny benchmark, a few steps. python train.py experiment=smoke
data:
  prepare:
    benchmark:
      sequences: 3
      frames: 4
      width: 128
      height: 96
  batch_size: 2
  num_workers: 0
trainer:
  max_epochs: 2
  log_every_n_steps: 1
model:
  encoder: tiny
  panels: 2
