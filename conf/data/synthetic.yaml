# The synthetic surgical stereo benchmark (StereoKP layout), generated on first use under
# logs/cache and rebuilt only when `data.benchmark` changes. Labels come from the ensemble;
# eval_depth is the true depth.
defaults:
  - /benchmark@benchmark: default

_target_: cmde.data.datamodule.DepthDataModule
name: synthetic
batch_size: 4
num_workers: 2
render_workers: 2
ensemble: ${ensemble}       # writes the missing sidecars in prepare_data
reader:
  _target_: cmde.data.stereokp.StereoKP
  _partial_: true
  name: synthetic
  root: ${paths.cache_dir}/synthetic
  sidecar_root: ${paths.cache_dir}/sidecars/synthetic
  label: ensemble
  min_depth: 1.0
  max_depth: 200.0
  sigma: ${confidence.sigma}
  w_ref: ${confidence.w_ref}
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
