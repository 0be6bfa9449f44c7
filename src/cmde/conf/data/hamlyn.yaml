# Rectified Hamlyn (docs/data.md):   python train.py data=hamlyn data.root=DIR
# Labels: the distributed depth01/ maps; P_c from the ensemble's sidecars
# (cmde-sidecars data=hamlyn data.root=DIR writes them).
_target_: cmde.data.datamodule.DepthDataModule
name: hamlyn
root: ${paths.data_dir}/hamlyn
sidecar_root: ${paths.data_dir}/sidecars/hamlyn
depth_range: [1.0, 150.0]     # mm: the usual Hamlyn evaluation range (some papers use 300)
batch_size: 4
num_workers: 4
reader:
  _target_: cmde.data.hamlyn.Hamlyn
  _partial_: true
  name: hamlyn
  label: auto
  exclude: [rectified09]        # usually left out
  splits:                       # validation videos 1, 4, 19, 20 (also the test set); train = the rest
    val: [rectified01, rectified04, rectified19, rectified20]
    test: [rectified01, rectified04, rectified19, rectified20]
train_transform:               # sequence groups differ in resolution: one size for every batch
  _target_: cmde.data.transforms.Compose
  transforms:
    - {_target_: cmde.data.transforms.Resize, height: 280, width: 350}
    - {_target_: cmde.data.transforms.RandomHorizontalFlip, p: 0.5}
    - {_target_: cmde.data.transforms.ColorJitter, brightness: 0.2, contrast: 0.2, saturation: 0.2}
eval_transform:
  _target_: cmde.data.transforms.Compose
  transforms:
    - {_target_: cmde.data.transforms.Resize, height: 280, width: 350}
