# @package _global_
# Arm D_all: the baseline trained on the true depth of every pixel.
study:
  arm: D_all
  arm_name: true depth, every pixel
model:
  ch: false
loss:
  cal: false
data:
  reader:
    label: depth
    label_mask: all
