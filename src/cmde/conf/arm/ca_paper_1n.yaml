# @package _global_
# Arm C_1n (docs/science.md P6): CA (CH + CAL) with SiLog's earlier 1/N form, beside C's sum_w.
defaults:
  - ca
  - _self_

study:
  arm: C_1n
  arm_name: CA (CH + CAL), SiLog paper_1n
loss:
  cal_norm: paper_1n
