# The paper's loss: plain sum of the terms; cal multiplies each depth term per pixel by P_c.
_target_: cmde.losses.ConfidenceAwareLoss
cal: true
silog: 1.0
gradient: 1.0
smoothness: 1.0
bce: 1.0               # confidence head only (model.ch=true)
