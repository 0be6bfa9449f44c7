# P_c = exp(-var / (2 σ_eff²)), σ_eff = sigma · W / w_ref (W: the frame's stored width, px), and
# the rule for members that gave no answer; cmde.confidence.rule. Training passes it to the data
# (train.yaml: data.confidence). docs/design.md says why `missing` defaults to what it does.
_target_: cmde.confidence.rule.ConfidenceRule
sigma: 0.7      # the paper's σ, in px at the reference width
w_ref: 640      # reference image width for sigma (px)
missing: fraction          # penalty | answers | fraction: how members without an answer lower P_c
missing_disagreement: 8.0  # penalty only: px at w_ref one missing member counts as (4 px at 320 px)
required: true  # a stereo frame without its sidecar is an error; false: P_c = 1 there (warned once)
