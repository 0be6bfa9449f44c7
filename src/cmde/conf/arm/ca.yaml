# @package _global_
# Arm C: confidence-aware (CH + CAL), the paper's DAv1-CA.
model:
  ch: true
loss:
  cal: true
