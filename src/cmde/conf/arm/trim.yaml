# @package _global_
# Arm B_trim (needs no ensemble): the baseline with Depth Anything V2's pseudo-label rule, each
# image's 10 % largest SiLog residuals left out of the loss (docs/science.md Part III).
study:
  arm: B_trim
  arm_name: trimmed (DAv2, top 10 % residuals out)
model:
  ch: false
loss:
  cal: false
  trim: 0.1
