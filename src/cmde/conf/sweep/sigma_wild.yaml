# @package _global_
# σ sensitivity in the paper's regime: CA (CH + CAL) on the wild benchmark, fine-tuned from the
# prior (experiment=wild), 3 training seeds per σ (docs/science.md):
#   python train.py -m sweep=sigma_wild
#   cmde-report logs/sigma_wild/multiruns/<time>
defaults:
  - /experiment/wild

task_name: sigma_wild
hydra:
  sweeper:                  # 15 jobs
    params:
      label_confidence.sigma: 0.2,0.35,0.5,0.7,1.0
      seed: 0,1,2
