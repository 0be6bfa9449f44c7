# cmde-sidecars data=<name> ensemble=sgbm   (ensemble → sidecars for every split)
defaults:
  - paths: default
  - hydra: default
  - data: synthetic
  - benchmark: null        # benchmark=wild: another synthetic benchmark (conf/benchmark/)
  - ensemble: sgbm
  - _self_

task_name: sidecars
overwrite: false      # replace sidecars made by a different ensemble
batch_size: 1
num_workers: 1
trainer:              # Lightning Trainer arguments: e.g. trainer.devices=4 trainer.strategy=ddp
  accelerator: auto
  devices: 1
  strategy: auto
