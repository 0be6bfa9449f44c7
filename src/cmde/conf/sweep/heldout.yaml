# @package _global_
# The held-out benchmark: baseline against CA (CH + CAL) on another seed of the generator
# (benchmark seed 1), on which no choice was made — the missing-answer rule, the smoke model, σ
# and the lever were chosen on the default benchmark (seed 0) — with 5 training seeds:
#   python train.py -m sweep=heldout [any other overrides]
#   cmde-report logs/heldout/multiruns/<time>    (its table, printed at the end of the sweep)
task_name: heldout
data:
  prepare:
    benchmark:
      seed: 1
loss:
  cal: ${model.ch}            # CAL with CH: baseline vs CA
test_last: true             # the last weights too: best-by-val/are against last (cmde-report checkpoint=last)
hydra:
  sweeper:                  # 10 jobs
    params:
      model.ch: false,true
      seed: 0,1,2,3,4
