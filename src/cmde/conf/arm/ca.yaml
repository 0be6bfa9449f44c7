# @package _global_
# Arm C: confidence-aware (CH + CAL), the paper's DAv1-CA.
study:
  arm: C
  arm_name: CA (CH + CAL)
model:
  ch: true
loss:
  cal: true
