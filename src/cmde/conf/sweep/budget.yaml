# @package _global_
# Does the gain of confidence-awareness grow with the training budget? The baseline against CA
# (CH + CAL) at twice the default schedule (20 epochs; OneCycleLR stretches with it), 5 seeds:
#   python train.py -m sweep=budget [trainer.max_epochs=N]
#   cmde-report logs/budget/multiruns/<time>    (its table, printed at the end of the sweep)
task_name: budget
loss:
  cal: ${model.ch}            # CAL with CH: baseline vs CA
trainer:
  max_epochs: 20
test_last: true             # the last weights too: best-by-val/are against last (cmde-report checkpoint=last)
hydra:
  sweeper:                  # 10 jobs
    params:
      model.ch: false,true
      seed: 0,1,2,3,4
