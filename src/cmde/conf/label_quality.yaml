# cmde-label-quality data=<name> [split=all|train|val|test|[train,val]] [label_confidence.sigma=0.7]
#   [label_confidence.missing=penalty|answers|fraction]; -m label_confidence.missing=penalty,answers,fraction compares them
defaults:
  - paths: default
  - hydra: default
  - data: synthetic
  - benchmark: null        # benchmark=wild: another synthetic benchmark (conf/benchmark/)
  - ensemble: sgbm          # data=synthetic: the ensemble whose sidecars are judged (built if missing)
  - label_confidence: default
  - _self_

task_name: label_quality
split: all          # all | train | val | test, or a list of splits, e.g. [train,val]
outlier: 0.1        # abs_rel above which a label pixel counts as wrong
correct: 0.05       # abs_rel below which a label pixel counts as correct (its mean P_c is reported)
num_workers: 2      # reading processes
out: ${paths.output_dir}
