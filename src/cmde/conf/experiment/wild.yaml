# @package _global_
# The paper's regime on a CPU (docs/science.md): the wild benchmark (StereoKP-like), fine-tuned
# from the prior (model.pretrained=prior, built on first use) with the paper's schedule scaled
# to the CPU — OneCycleLR with 1 % linear warm-up; its peak learning rate was chosen once, on the
# validation split, for the baseline arm alone: of 3e-5, 1e-4 and 3e-4 (seeds 0 and 1) the one
# whose baseline is nearest the true depth (docs/science.md R3). Checkpoints are picked by the
# P_c-weighted validation loss, the same criterion for every arm; the last weights are tested too
# (test_last: the less noisy of the two, docs/science.md R8).
#   python train.py experiment=wild [arm=baseline|ca|…]      (sweep=regime: the whole study)
defaults:
  - override /benchmark: wild

task_name: wild
model:
  pretrained: prior
  lr: 3.0e-5
  pct_start: 0.01
  fit_metrics: loss          # the validation inside fit computes its losses only: the cheapest
  panels: 0
trainer:
  max_epochs: 4              # 24 sequences × 8 frames at batch 4: 192 steps (a job ≤ 3 min on 2 CPU cores)
callbacks:
  checkpoint:
    monitor: val/weighted_loss
test_last: true
video_metrics: false         # 8-frame sequences: the video study is docs/science.md §8's
