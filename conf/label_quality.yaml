# python -m cmde.label_quality data=<name> [split=all|train|val|test] [confidence.sigma=0.7]
defaults:
  - paths: default
  - hydra: default
  - data: synthetic
  - ensemble: sgbm          # data=synthetic: the ensemble whose sidecars are judged (built if missing)
  - confidence: default
  - _self_

task_name: label_quality
split: all          # all | train | val | test
outlier: 0.1        # abs_rel above which a label pixel counts as wrong
num_workers: 2      # reading processes
out: ${paths.output_dir}
