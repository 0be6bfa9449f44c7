# @package _global_
# Arm F_swap (control): CAL with each training frame given another frame's whole P_c map (docs/science.md
# P7): P_c's histogram and spatial structure kept, only where it falls wrong.
study:
  arm: F_swap
  arm_name: CAL, swapped P_c maps
model:
  ch: false
loss:
  cal: true
  cal_weights: swapped
