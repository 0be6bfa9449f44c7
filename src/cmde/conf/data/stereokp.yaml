# StereoKP (docs/data.md): rectified stereo video with instrument keypoints.
# Label depth from depth/ where present, else from the ensemble's sidecars
# (cmde-sidecars data=stereokp writes them).   python train.py data=stereokp data.root=DIR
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
  splits: null                 # or {val: [SEQ, ...], test: [SEQ, ...]}; else ROOT/splits/*.txt, else all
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
