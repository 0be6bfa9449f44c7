# Run-to-run spread: the same config over 3 training seeds.
#   python train.py -m --config-dir sweeps --config-name seeds
#   python -m cmde.report logs/seeds/multiruns/<time>    (its table, printed at the end of the sweep)
defaults:
  - train
  - _self_

task_name: seeds
hydra:
  sweeper:
    params:
      seed: 0,1,2
