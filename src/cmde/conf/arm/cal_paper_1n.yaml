# @package _global_
# Arm C_cal_1n (docs/science.md P6): CAL alone with SiLog's earlier 1/N form, beside C_cal's sum_w.
defaults:
  - cal
  - _self_

study:
  arm: C_cal_1n
  arm_name: CAL alone, SiLog paper_1n
loss:
  cal_norm: paper_1n
