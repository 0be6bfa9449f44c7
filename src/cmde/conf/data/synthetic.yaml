# The synthetic surgical stereo benchmark (StereoKP layout), generated on first use under
# logs/cache: `prepare` renders it (config: prepare.benchmark) and writes the ensemble's
# sidecars. Each benchmark config and each ensemble config gets its own folder (a short hash
# of the config), so changing either, or sweeping over it, never replaces anything.
# Labels come from the ensemble; eval_depth is the true depth (data.reader.label=depth trains on it).
defaults:
  - /benchmark@prepare.benchmark: default

_target_: cmde.data.datamodule.DepthDataModule
name: synthetic
root: ${paths.cache_dir}/synthetic/${cmde.digest:${.prepare.benchmark}}
sidecar_root: ${paths.cache_dir}/sidecars/synthetic/${cmde.digest:${.prepare.benchmark}}-${cmde.digest:${oc.select:ensemble,null}}
depth_range: [1.0, 200.0]     # mm: label validity, evaluation range and the metric output's maximum
batch_size: 4
num_workers: 2
prepare:                      # derived data, built in prepare_data (cmde.training.derived_data.Preparer)
  _target_: cmde.training.derived_data.Preparer
  _recursive_: false          # the ensemble is built only when sidecars are written
  ensemble: ${oc.select:ensemble,null}   # the entry point's ensemble writes the missing sidecars
  overwrite: false            # true: replace a benchmark / sidecars that disagree with this config
  render_workers: null        # render processes; null: one per core of this process
eval_label: ensemble          # val/test are judged against the ensemble's labels (and eval_depth), whatever trains
reader:
  _target_: cmde.data.stereokp.StereoKP
  _partial_: true
  name: synthetic
  label: ensemble             # the paper's: labels from the ensemble; depth: the true depth (gt_depth/)
  label_mask: all             # with label=depth: all | ensemble (only the pixels the ensemble labels)
  depth_folder: gt_depth      # the benchmark's depth files are its true depth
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
