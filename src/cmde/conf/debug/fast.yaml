# @package _global_
# python train.py debug=fast — one batch of train/val/test through everything, no checkpoints kept
trainer:
  fast_dev_run: true
  enable_progress_bar: false
test: false
