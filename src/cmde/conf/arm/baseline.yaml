# @package _global_
# Arm B: the baseline, trained on the ensemble's labels (no CH, no CAL).
study:
  arm: B
  arm_name: baseline (ensemble labels)
model:
  ch: false
loss:
  cal: false
