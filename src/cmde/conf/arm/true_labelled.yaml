# @package _global_
# Arm D, the ceiling: the baseline trained on the true depth, on the pixels the ensemble labels only.
study:
  arm: D
  arm_name: true depth, ensemble's pixels (ceiling)
model:
  ch: false
loss:
  cal: false
data:
  reader:
    label: depth
    label_mask: ensemble
