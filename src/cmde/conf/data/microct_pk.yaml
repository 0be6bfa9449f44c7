# MicroCT-PK: one folder per sequence (docs/data.md):   python train.py data=microct_pk data.root=DIR
# Labels: the micro-CT depth; P_c from sidecars where a right view exists, else 1.
_target_: cmde.data.datamodule.DepthDataModule
name: microct_pk
root: ${paths.data_dir}/microct_pk
sidecar_root: ${paths.data_dir}/sidecars/microct_pk
depth_range: [1.0, 150.0]     # mm
batch_size: 4
num_workers: 4
reader:
  _target_: cmde.data.microct.MicroCT
  _partial_: true
  name: microct_pk
  label: depth
  splits: null                 # null: the last folder (in name order) is held out; or {val: [NAME], test: [NAME]}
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
