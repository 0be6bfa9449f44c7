run:
  dir: ${paths.log_dir}/${task_name}/runs/${now:%Y-%m-%d_%H-%M-%S}
sweep:
  dir: ${paths.log_dir}/${task_name}/multiruns/${now:%Y-%m-%d_%H-%M-%S}
  subdir: ${hydra.job.num}
job:
  chdir: false
job_logging:
  root:
    handlers: [file]   # the console gets Lightning's own messages once; <run dir>/<task>.log gets all
callbacks:
  summary:
    _target_: cmde.config.runner.MultirunSummary   # prints the report command; exit 2 if a job had bad input
  snapshot:
    _target_: cmde.config.snapshot.SweepSnapshot   # every job composes from <sweep>/configs, copied at the start
