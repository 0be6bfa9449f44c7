# @package _global_
# Arm B_mc: the baseline with dropout p = 0.1 in the DPT decoder, trained so, for MC dropout's
# uncertainty at test time (docs/science.md Part III, Q2).
study:
  arm: B_mc
  arm_name: baseline, decoder dropout 0.1 (MC dropout)
model:
  ch: false
  head_dropout: 0.1
loss:
  cal: false
