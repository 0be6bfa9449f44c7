# @package _global_
# Arm C_cal: CAL alone (no confidence head).
study:
  arm: C_cal
  arm_name: CAL alone
model:
  ch: false
loss:
  cal: true
