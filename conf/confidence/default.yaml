# P_c = exp(-var / (2 σ_eff²)), σ_eff = sigma · W / w_ref (W: the frame's stored width, px);
# cmde.label_confidence. Training passes it to the data (train.yaml: data.confidence).
_target_: cmde.label_confidence.ConfidenceRule
sigma: 0.7      # the paper's σ, in px at the reference width
w_ref: 640      # reference image width for sigma (px)
required: true  # a stereo frame without its sidecar is an error; false: P_c = 1 there (warned once)
