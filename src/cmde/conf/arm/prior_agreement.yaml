# @package _global_
# Arm B_agree (needs no ensemble, EndoOmni-like): CAL with each label weighted by its agreement with
# the frozen prior's prediction, w = exp(−d²/(2τ²)), τ chosen on the validation labels
# (cmde.training.teacher; docs/science.md Part III). Needs model.pretrained (the prior).
study:
  arm: B_agree
  arm_name: weighted by agreement with the prior
model:
  ch: false
loss:
  cal: true
  cal_weights: prior_agreement
