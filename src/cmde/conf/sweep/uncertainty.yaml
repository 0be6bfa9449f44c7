# @package _global_
# The models of the uncertainty estimators' table (docs/science.md Part III, Q2), prior 0: B_mc (the
# baseline with dropout 0.1 in the DPT decoder, for MC dropout) and B (the deep ensemble's five
# members, from one commit) × training seeds 0–4.
#   python train.py -m sweep=uncertainty      (10 jobs, ≈ 35 min on 2 CPU cores)
#   cmde-evaluate ckpt=<a checkpoint> data=synthetic benchmark=wild uncertainty=[flip,mc_dropout] …
defaults:
  - /experiment/wild

task_name: uncertainty
hydra:
  sweeper:                  # 10 jobs
    params:
      arm: mc_dropout,baseline
      seed: 0,1,2,3,4
