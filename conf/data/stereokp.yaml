# StereoKP (README "Data layouts"): rectified stereo video with instrument keypoints.
# Label depth from depth/ where present, else from the ensemble's sidecars
# (python -m cmde.confidence data=stereokp writes them).   python train.py data=stereokp data.root=DIR
_target_: cmde.data.datamodule.DepthDataModule
name: stereokp
root: ${paths.data_dir}/stereokp
sidecar_root: ${paths.data_dir}/sidecars/stereokp
depth_range: [1.0, 300.0]     # mm: label validity, evaluation range and the metric output's maximum
batch_size: 4
num_workers: 4
reader:
  _target_: cmde.data.stereokp.StereoKP
  _partial_: true
  name: stereokp
  label: auto
train_transform:
  _target_: cmde.data.transforms.Compose
  transforms:
    - {_target_: cmde.data.transforms.Resize, scale: 1.0, multiple: 14}
    - {_target_: cmde.data.transforms.RandomHorizontalFlip, p: 0.5}
eval_transform:
  _target_: cmde.data.transforms.Compose
  transforms:
    - {_target_: cmde.data.transforms.Resize, scale: 1.0, multiple: 14}
