# Fine-tune stereo ensemble members (GMStereo), one per seed:
#   cmde-train-stereo -m seed=0,1,2,3,4 member.checkpoint=/path/gmstereo-scale1-....pth
defaults:
  - paths: default
  - hydra: default
  - data: synthetic         # its preparer renders the benchmark; no ensemble here, so no sidecars
  - benchmark: null        # benchmark=wild: another synthetic benchmark (conf/benchmark/)
  - trainer: default
  - logger: tensorboard
  - callbacks: stereo
  - _self_
  - sweep: null            # cmde-train-stereo -m sweep=stereo_members

task_name: train_stereo
seed: 0
ckpt_path: null           # resume: 'last' (this run directory's checkpoints/last.ckpt) or a path

member:
  _target_: cmde.training.stereo_module.StereoMember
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
  root: ${data.root}
  prepare: ${oc.select:data.prepare,null}
  seed: ${seed}             # the training order and every augmentation follow from it
  batch_size: 4
  num_workers: 2
  augment:
    _target_: cmde.stereo.data.StereoAugment
    crop: [128, 192]
    scale: [0.8, 1.2]
    jitter: 0.2
    asymmetric_p: 0.2
    vflip_p: 0.1

trainer:                    # the shared trainer group, run by steps
  max_epochs: null
  max_steps: 2000
  gradient_clip_val: 1.0
  val_check_interval: 500
  check_val_every_n_epoch: null
