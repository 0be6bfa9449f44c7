# @package _global_
# The trust study's σ (docs/science.md Part 0, P8): C and the swapped control F_swap at the same σ,
# training seeds 0 and 1, prior 0, SiLog in its sum_w form; σ 0.7 comes from sweep=trust and
# sweep=trust_controls, B and D (which do not use P_c) from sweep=trust.
#   python train.py -m sweep=trust_sigma      (12 jobs, ≈ 30 min on 2 CPU cores)
#   cmde-report logs/trust/multiruns/<time> logs/trust_controls/multiruns/<time> logs/trust_sigma/multiruns/<time>
defaults:
  - /experiment/wild

task_name: trust_sigma
hydra:
  sweeper:                  # 12 jobs
    params:
      arm: ca,swapped
      label_confidence.sigma: 0.2,0.35,1.0
      seed: 0,1
