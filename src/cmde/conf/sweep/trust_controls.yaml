# @package _global_
# The trust study's controls on prior 0 (docs/science.md Part 0, P6 and P7), beside sweep=trust's
# B, C and D: CAL alone and the pixel-shuffled control in SiLog's sum_w form, the swapped control
# (another frame's whole P_c map), and C, CAL alone and the shuffled control in the earlier 1/N form.
#   python train.py -m sweep=trust_controls      (18 jobs, ≈ 42 min on 2 CPU cores)
#   cmde-report logs/trust/multiruns/<time> logs/trust_controls/multiruns/<time>
defaults:
  - /experiment/wild

task_name: trust_controls
hydra:
  sweeper:                  # 18 jobs
    params:
      arm: cal,shuffled,swapped,ca_paper_1n,cal_paper_1n,shuffled_paper_1n
      seed: 0,1,2
