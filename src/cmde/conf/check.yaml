# cmde-check data=<name> data.root=DIR [label_confidence.required=false]
defaults:
  - paths: default
  - hydra: default
  - data: synthetic
  - benchmark: null        # benchmark=wild: another synthetic benchmark (conf/benchmark/)
  - ensemble: sgbm          # only names data=synthetic's sidecar folder (a hash of the ensemble config)
  - label_confidence: default
  - _self_

task_name: check
num_workers: 2      # reading processes
