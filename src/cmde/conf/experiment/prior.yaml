# @package _global_
# Build the prior (conf/prior/default.yaml, cmde.training.prior) into logs/cache/prior/<digest>/, or say
# where it already is: python train.py experiment=prior [prior.epochs=… prior.lr=…]
# Every training value comes from prior.*, the cache key (other overrides that would change the
# weights are refused). model.pretrained=prior in any run builds it the same way when missing.
task_name: prior
build_prior: true
seed: ${prior.seed}
data:
  prepare:
    benchmark: ${prior.benchmark}
    ensemble: null          # exact depth: no stereo labels, no sidecars
  sidecar_root: null
  batch_size: ${prior.batch_size}
  eval_label: depth
  reader:
    label: depth
model:
  encoder: ${prior.encoder}
  pretrained: null
  ch: false
  lr: ${prior.lr}
  pct_start: 0.01
  panels: 0
loss:
  cal: false
trainer:
  max_epochs: ${prior.epochs}
callbacks:
  checkpoint: null          # the prior is its last weights
test: false
calibrate: false
video_metrics: false
memorisation: false
