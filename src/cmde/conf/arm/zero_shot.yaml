# @package _global_
# Arm A of the regime study (docs/science.md): the starting weights (the prior) as they are.
study:
  arm: A
  arm_name: the prior, zero-shot
  only_seed: 0            # no seed changes the starting weights' result: the jobs of other seeds are skipped
trainer:
  max_epochs: 0
model:
  ch: false
loss:
  cal: false
