# cmde-synth out=DIR [benchmark=wild] [sequences=8 frames=50 width=320 height=256 seed=0 ...]   (benchmark: conf/benchmark/)
defaults:
  - paths: default
  - hydra: default
  - benchmark@_here_: default   # benchmark=wild (cmde-synth names this entry so: cmde.cli.synth)
  - _self_

task_name: synth
out: ${paths.output_dir}/synthetic   # default: inside this run's folder (data=synthetic caches its own)
workers: 2          # render processes
overwrite: false    # replace a folder that holds a benchmark made with another config
