# The CH × CAL grid (baseline, +CAL, +CH, +CAL+CH):
#   python train.py -m --config-dir sweeps --config-name ablation
defaults:
  - train
  - _self_

task_name: ablation
hydra:
  sweeper:
    params:
      model.ch: true,false
      loss.cal: true,false
