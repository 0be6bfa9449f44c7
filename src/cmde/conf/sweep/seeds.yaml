# @package _global_
# Run-to-run spread: the same config over 3 training seeds.
#   python train.py -m sweep=seeds
#   cmde-report logs/seeds/multiruns/<time>    (its table, printed at the end of the sweep)
task_name: seeds
hydra:
  sweeper:                  # 3 jobs
    params:
      seed: 0,1,2
