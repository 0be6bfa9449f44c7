# @package _global_
# The models of the uncertainty estimators' table (docs/science.md Part III, Q2), prior 0: B_mc (the
# baseline with dropout 0.1 in the DPT decoder, for MC dropout) × training seeds 0–4. The deep
# ensemble's two more baselines: python train.py -m sweep=trust arm=baseline seed=3,4 prior.seed=0
#   python train.py -m sweep=uncertainty      (5 jobs, ≈ 17 min on 2 CPU cores)
#   cmde-evaluate ckpt=<C's best> data=synthetic benchmark=wild uncertainty=[flip] …
defaults:
  - /experiment/wild

task_name: uncertainty
hydra:
  sweeper:                  # 5 jobs
    params:
      arm: mc_dropout
      seed: 0,1,2,3,4
