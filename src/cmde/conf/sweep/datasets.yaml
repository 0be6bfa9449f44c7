# @package _global_
# Baseline (no CH, no CAL) vs CA (CH + CAL) on each dataset (Table 4). Each dataset is looked
# for under paths.data_dir in its distributed layout (docs/data.md), e.g. data/hamlyn:
#   python train.py -m sweep=datasets paths.data_dir=/data
#   cmde-report logs/datasets/multiruns/<time>
# Write each stereo dataset's sidecars first (cmde-sidecars data=<name> ...).
task_name: datasets
loss:
  cal: ${model.ch}            # CAL with CH: the two variants of the paper's Table 4
hydra:
  sweeper:                  # 10 jobs
    params:
      data: stereokp,microct_se,microct_pk,hamlyn,davinci
      model.ch: false,true
