# @package _global_
# DAv1-B (the paper's baseline): the paper recipe without confidence head and confidence-aware loss.
defaults:
  - paper

model:
  ch: false
loss:
  cal: false
