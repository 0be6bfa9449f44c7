# @package _global_
# Full fine-tuning against LoRA (model.finetune), 3 training seeds, on the default benchmark with
# the default CA model (CH + CAL, tiny encoder, from scratch: no pretrained encoder exists at this
# size, so LoRA adapts a random frozen encoder — a lower bound for what it does from DAv1 weights):
#   python train.py -m sweep=finetune
#   cmde-report logs/finetune/multiruns/<time>    (its table, printed at the end of the sweep)
task_name: finetune
test_last: true             # the last weights too: best-by-val/are against last (cmde-report checkpoint=last)
hydra:
  sweeper:                  # 6 jobs
    params:
      model.finetune: full,lora
      seed: 0,1,2
