# The paper's loss: plain sum of the terms; cal multiplies each depth term per pixel by P_c.
_target_: cmde.training.losses.ConfidenceAwareLoss
cal: true
cal_weights: confidence   # confidence (P_c, the paper) | shuffled | swapped | oracle: the controls of the regime study | prior_agreement: no ensemble
agreement_tau: null       # prior_agreement's τ (log depth); null: chosen on the validation labels at fit start
cal_norm: sum_w           # SiLog's weighted moments over Σw, times the mean weight | paper_1n: both over N (docs/science.md P6)
trim: 0.0                 # share of each image's labelled pixels left out by SiLog residual (DAv2's rule: 0.1)
robust: none              # none (SiLog) | gnll: Gaussian NLL of a learned variance instead (model.variance_head=true)
silog: 1.0
gradient: 1.0
smoothness: 1.0
bce: 1.0               # confidence head only (model.ch=true)
gnll: 1.0              # loss.robust=gnll only
