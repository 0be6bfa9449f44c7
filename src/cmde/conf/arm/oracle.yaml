# @package _global_
# Arm E (diagnostic): CAL with oracle weights, 1 where the label is within 5 % of the truth, else 0.
study:
  arm: E
  arm_name: CAL, oracle weights
model:
  ch: false
loss:
  cal: true
  cal_weights: oracle
