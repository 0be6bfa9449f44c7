# DaVinci stereo (docs/data.md), no depth:  cmde-sidecars data=davinci data.root=DIR
# then python train.py data=davinci data.root=DIR. Labels are the ensemble's Z = f·B / d̄.
_target_: cmde.data.datamodule.DepthDataModule
name: davinci
root: ${paths.data_dir}/daVinci
sidecar_root: ${paths.data_dir}/sidecars/davinci
depth_range:                   # mm, as disparities through the reader's f·B: 384 px (the width) … 2 px
  - ${cmde.depth:${..reader.focal_px},${..reader.baseline_mm},384}
  - ${cmde.depth:${..reader.focal_px},${..reader.baseline_mm},2}
batch_size: 4
num_workers: 4
reader:
  _target_: cmde.data.davinci.DaVinci
  _partial_: true
  name: davinci
  label: ensemble
  focal_px: 373.0              # no published camera: nominal f (px) and B (mm); median-scaled
  baseline_mm: 5.0             # metrics do not depend on them
  val_fraction: 0.1            # the last 10 % of train/ validates
train_transform:
  _target_: cmde.data.transforms.Compose
  transforms:
    - {_target_: cmde.data.transforms.Resize, scale: 1.0, multiple: 14}
    - {_target_: cmde.data.transforms.RandomHorizontalFlip, p: 0.5}
    - {_target_: cmde.data.transforms.ColorJitter, brightness: 0.2, contrast: 0.2, saturation: 0.2}
eval_transform:
  _target_: cmde.data.transforms.Compose
  transforms:
    - {_target_: cmde.data.transforms.Resize, scale: 1.0, multiple: 14}
