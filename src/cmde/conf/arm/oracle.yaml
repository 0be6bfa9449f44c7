# @package _global_
# Arm E (diagnostic): CAL with oracle weights, 1 where the label is within 5 % of the truth, else 0.
model:
  ch: false
loss:
  cal: true
  cal_weights: oracle
