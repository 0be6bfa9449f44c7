# @package _global_
# Arm D′: the baseline trained on the true depth of every pixel.
model:
  ch: false
loss:
  cal: false
data:
  reader:
    label: depth
    label_mask: all
