# SGD with Nesterov momentum (lr = model.lr, OneCycleLR's peak): python train.py optimizer=sgd model.lr=1e-2
_target_: torch.optim.SGD
_partial_: true
momentum: 0.9
nesterov: true
weight_decay: 1.0e-4
