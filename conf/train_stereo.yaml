# Fine-tune stereo ensemble members (GMStereo), one per seed:
#   python -m cmde.stereo.train -m seed=0,1,2,3,4 member.checkpoint=/path/gmstereo-scale1-....pth
defaults:
  - paths: default
  - hydra: default
  - data: synthetic
  - ensemble: sgbm          # only referenced by the data config; stereo training needs no sidecars
  - confidence: default
  - _self_

task_name: train_stereo
seed: 0

member:
  _target_: cmde.stereo.module.StereoMember
  config: scale1            # scale1 | scale2 | scale2-regrefine3
  checkpoint: null          # official gmstereo-*.pth to start from; null = from scratch
  lr: 4.0e-4
  weight_decay: 1.0e-4
  pct_start: 0.05
  max_disparity: 400
  gamma: 0.9

stereo_data:
  _target_: cmde.stereo.data.StereoDataModule
  reader: ${data.reader}
  benchmark: ${oc.select:data.benchmark,null}   # generated on first use (no sidecars needed)
  render_workers: ${oc.select:data.render_workers,1}
  batch_size: 4
  num_workers: 2
  augment:
    _target_: cmde.stereo.data.StereoAugment
    crop: [128, 192]
    scale: [0.8, 1.2]
    jitter: 0.2
    asymmetric_p: 0.2
    vflip_p: 0.1

trainer:
  _target_: lightning.pytorch.Trainer
  default_root_dir: ${paths.output_dir}
  accelerator: auto
  devices: 1
  max_steps: 2000
  gradient_clip_val: 1.0
  val_check_interval: 500
  check_val_every_n_epoch: null
  log_every_n_steps: 10
  enable_progress_bar: true

logger:
  _target_: lightning.pytorch.loggers.TensorBoardLogger
  save_dir: ${paths.output_dir}
  name: tensorboard
  version: ""
  default_hp_metric: false

callbacks:
  lr_monitor:
    _target_: lightning.pytorch.callbacks.LearningRateMonitor
    logging_interval: step
