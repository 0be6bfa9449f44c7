# @package _global_
# The CH × CAL grid (baseline, +CAL, +CH, +CAL+CH):
#   python train.py -m sweep=ablation
#   cmde-report logs/ablation/multiruns/<time>    (its table, printed at the end of the sweep)
task_name: ablation
test_last: true             # the last weights too: best-by-val/are against last (cmde-report checkpoint=last)
hydra:
  sweeper:                  # 4 jobs
    params:
      model.ch: true,false
      loss.cal: true,false
