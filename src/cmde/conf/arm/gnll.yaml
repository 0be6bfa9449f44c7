# @package _global_
# Arm B_gnll (needs no ensemble): the baseline with a learned per-pixel variance of log depth,
# trained with the Gaussian NLL in place of SiLog (Kendall & Gal 2017; docs/science.md Part III).
study:
  arm: B_gnll
  arm_name: learned variance (Gaussian NLL)
model:
  ch: false
  variance_head: true
loss:
  cal: false
  robust: gnll
