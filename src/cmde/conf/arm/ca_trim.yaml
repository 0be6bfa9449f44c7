# @package _global_
# Arm C_trim: CA (CH + CAL) with DAv2's trimming too: whether the two combine (docs/science.md Part III).
study:
  arm: C_trim
  arm_name: CA + trimmed
model:
  ch: true
loss:
  cal: true
  trim: 0.1
