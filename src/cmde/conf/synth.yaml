# cmde-synth out=DIR [sequences=8 frames=50 width=320 height=256 seed=0 ...]   (defaults: benchmark/default.yaml)
defaults:
  - paths: default
  - hydra: default
  - benchmark@_here_: default
  - _self_

task_name: synth
out: ${paths.output_dir}/synthetic   # default: inside this run's folder (data=synthetic caches its own)
workers: 2          # render processes
overwrite: false    # replace a folder that holds a benchmark made with another config
