# @package _global_
# Arm B: the baseline, trained on the ensemble's labels (no CH, no CAL).
model:
  ch: false
loss:
  cal: false
