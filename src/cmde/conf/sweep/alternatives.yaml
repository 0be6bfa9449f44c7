# @package _global_
# Is the ensemble needed? (docs/science.md Part III, Q1): the arms that fight noisy labels without
# an ensemble — trimming (B_trim), a learned variance (B_gnll), agreement with the frozen prior
# (B_agree) — and CA with trimming (C_trim) × training seeds 0–2 × priors 0–2, trained as the
# trust study's arms; B, C and D are sweep=trust's runs.
#   python train.py -m sweep=alternatives      (36 jobs, ≈ 2 h on 2 CPU cores)
#   cmde-report logs/trust/multiruns/<time> logs/alternatives/multiruns/<time>
defaults:
  - /experiment/wild

task_name: alternatives
hydra:
  sweeper:                  # 36 jobs, one prior after another
    params:
      prior.seed: 0,1,2
      arm: trim,gnll,prior_agreement,ca_trim
      seed: 0,1,2
