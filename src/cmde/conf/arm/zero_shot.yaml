# @package _global_
# Arm A of the regime study (docs/science.md): the starting weights (the prior) as they are.
study:
  arm: A
  arm_name: the prior, zero-shot
trainer:
  max_epochs: 0
model:
  ch: false
loss:
  cal: false
