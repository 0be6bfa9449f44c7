# The depth model's optimiser, a partial: DepthModule calls it with the trainable parameters and
# lr = model.lr (OneCycleLR's peak, so no lr here). optimizer=sgd, or any torch.optim class:
#   python train.py optimizer._target_=torch.optim.RAdam
_target_: torch.optim.AdamW
_partial_: true
weight_decay: 0.01
