# @package _global_
# Arm F_1n (docs/science.md P6): CAL with P_c shuffled among each image's pixels, SiLog's earlier 1/N form.
defaults:
  - shuffled
  - _self_

study:
  arm: F_1n
  arm_name: CAL, shuffled P_c, SiLog paper_1n
loss:
  cal_norm: paper_1n
