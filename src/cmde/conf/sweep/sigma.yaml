# @package _global_
# σ sensitivity (paper: 0.2, 0.5, 0.7, 1.0; here also 0.35 and 1.4), CAL + CH on. Sidecars
# store the ensemble's statistics, so the ensemble runs once and each job derives its own P_c.
#   python train.py -m sweep=sigma [any other overrides]
#   cmde-report logs/sigma/multiruns/<time>    (its table, printed at the end of the sweep)
task_name: sigma
hydra:
  sweeper:                  # 6 jobs
    params:
      label_confidence.sigma: 0.2,0.35,0.5,0.7,1.0,1.4
