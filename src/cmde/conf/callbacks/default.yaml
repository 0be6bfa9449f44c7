checkpoint:             # the best epoch by val/are: what validation, test and predict use
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  filename: "epoch{epoch:03d}"
  auto_insert_metric_name: false
  monitor: val/are
  mode: min
  save_last: false
resume:                 # checkpoints/last.ckpt every N steps: a kill loses at most N (ckpt_path=last, cmde.training.resume)
  _target_: cmde.training.resume.ResumeCheckpoint
  run_dir: ${paths.output_dir}
  every_n_train_steps: 50
divergence:             # the first non-finite loss or gradient ends the run with one line (cmde.training.divergence)
  _target_: cmde.training.divergence.StopOnDivergence
lr_monitor:
  _target_: lightning.pytorch.callbacks.LearningRateMonitor
  logging_interval: step
