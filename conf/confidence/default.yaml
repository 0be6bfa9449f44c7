# P_c = exp(-var / (2 σ_eff²)), σ_eff = sigma · W / w_ref (W: the frame's stored width, px).
sigma: 0.7      # the paper's σ, in px at the reference width
w_ref: 640      # reference image width for sigma (px)
