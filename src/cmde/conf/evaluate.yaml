# cmde-evaluate ckpt=PATH data=[synthetic,stereokp] [alignment=median]
# Each dataset is composed exactly as `python train.py data=<name>` would (with the paths.*,
# confidence.*, data.* and ensemble overrides of this command), then its test split is evaluated.
defaults:
  - paths: default
  - hydra: default
  - data: [synthetic]   # the datasets (one row each); their merged node is not used
  - benchmark: null      # benchmark=wild: the synthetic dataset's benchmark (conf/benchmark/)
  - _self_

task_name: evaluate
ckpt: ???
alignment: median       # median | scale_shift | none (per image, before ARE / δ1)
uncertainty: []         # estimators of the model's own error: flip | mc_dropout | deep_ensemble (cmde.models.uncertainty)
passes: 10              # MC dropout's passes (the model needs model.head_dropout > 0)
members: []             # deep_ensemble: the other checkpoints (ckpt is the first member)
trainer:
  accelerator: auto
  devices: 1
  strategy: auto          # ddp with devices > 1
  use_distributed_sampler: false   # cmde.data.sampling: every test frame once over all ranks
