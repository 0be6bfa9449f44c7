# The paper's loss: plain sum of the terms; cal multiplies each depth term per pixel by P_c.
_target_: cmde.training.losses.ConfidenceAwareLoss
cal: true
cal_weights: confidence   # confidence (P_c, the paper) | shuffled | oracle: the controls of the regime study
silog: 1.0
gradient: 1.0
smoothness: 1.0
bce: 1.0               # confidence head only (model.ch=true)
