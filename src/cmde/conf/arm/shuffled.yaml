# @package _global_
# Arm F (control): CAL with P_c permuted among each image's pixels — what re-weighting alone does.
study:
  arm: F
  arm_name: CAL, shuffled P_c
model:
  ch: false
loss:
  cal: true
  cal_weights: shuffled
