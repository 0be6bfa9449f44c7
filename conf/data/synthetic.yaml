# The synthetic surgical stereo benchmark (StereoKP layout), generated on first use under
# logs/cache: `prepare` renders it (config: prepare.benchmark) and writes the ensemble's
# sidecars, and rebuilds both when their config changes. Labels come from the ensemble;
# eval_depth is the true depth.
defaults:
  - /benchmark@prepare.benchmark: default

_target_: cmde.data.datamodule.DepthDataModule
name: synthetic
root: ${paths.cache_dir}/synthetic
sidecar_root: ${paths.cache_dir}/sidecars/synthetic
batch_size: 4
num_workers: 2
prepare:                      # derived data, built in prepare_data (cmde.prepare.Preparer)
  _target_: cmde.prepare.Preparer
  ensemble: ${oc.select:ensemble,null}   # the entry point's ensemble writes the missing sidecars
  overwrite: true             # a cache: replace what another benchmark or ensemble config made
  render_workers: 2
reader:
  _target_: cmde.data.stereokp.StereoKP
  _partial_: true
  name: synthetic
  label: ensemble
  min_depth: 1.0
  max_depth: 200.0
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
