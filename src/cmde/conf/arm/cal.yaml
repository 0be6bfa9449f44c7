# @package _global_
# Arm C′: CAL alone (no confidence head).
model:
  ch: false
loss:
  cal: true
