# SCARED keyframes (docs/data.md), rectified by cmde from each keyframe's calibration:
#   cmde-sidecars data=scared data.root=DIR, then python train.py data=scared data.root=DIR
_target_: cmde.data.datamodule.DepthDataModule
name: scared
root: ${paths.data_dir}/scared
sidecar_root: ${paths.data_dir}/sidecars/scared
depth_range: [1.0, 150.0]     # mm
batch_size: 4
num_workers: 4
reader:
  _target_: cmde.data.scared.SCARED
  _partial_: true
  name: scared
  label: auto
  splits:                       # datasets 1–6 train (the rest), 7 validates, 8 and 9 test (the challenge's)
    val: [dataset_7]
    test: [dataset_8, dataset_9]
train_transform:
  _target_: cmde.data.transforms.Compose
  transforms:
    - {_target_: cmde.data.transforms.Resize, scale: 0.5, multiple: 14}
    - {_target_: cmde.data.transforms.RandomHorizontalFlip, p: 0.5}
    - {_target_: cmde.data.transforms.ColorJitter, brightness: 0.2, contrast: 0.2, saturation: 0.2}
eval_transform:
  _target_: cmde.data.transforms.Compose
  transforms:
    - {_target_: cmde.data.transforms.Resize, scale: 0.5, multiple: 14}
