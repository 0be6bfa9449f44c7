# @package _global_
# The trust study (docs/science.md Part 0, P2): arms A (the prior as it is), B, C and D × training
# seeds 0–2 × priors 0–2 (prior.seed: its own training seed and rendering of the prior's domain,
# each built once) on the wild benchmark, benchmark seed 0, SiLog in its sum_w form.
#   python train.py -m sweep=trust      (36 jobs; A runs at seed 0 only: 6 skipped; ≈ 65 min on 2 CPU cores)
#   cmde-report logs/trust/multiruns/<time>     (the headline: the best checkpoint by val/weighted_loss)
defaults:
  - /experiment/wild

task_name: trust
hydra:
  sweeper:                  # 36 jobs
    params:
      arm: zero_shot,baseline,ca,true_labelled
      seed: 0,1,2
      prior.seed: 0,1,2
