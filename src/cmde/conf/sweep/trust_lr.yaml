# @package _global_
# Every arm tuned alike (docs/science.md Part 0, P5), prior 0: B, C, C_cal and D at each peak
# learning rate, 2 seeds; cmde-report chooses each arm's rate by its mean val/weighted_loss and
# gives G at every rate and at each arm's own. The 3e-5 jobs of B, C and D seeds 0–1 are
# sweep=trust's: leave them out with model.lr=1e-5,1e-4,3e-4 for those arms.
#   python train.py -m sweep=trust_lr      (32 jobs, ≈ 75 min on 2 CPU cores)
#   cmde-report logs/trust/multiruns/<time> logs/trust_lr/multiruns/<time>
defaults:
  - /experiment/wild

task_name: trust_lr
hydra:
  sweeper:                  # 32 jobs
    params:
      arm: baseline,ca,cal,true_labelled
      model.lr: 1e-5,3e-5,1e-4,3e-4
      seed: 0,1
