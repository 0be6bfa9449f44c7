# Multi-GPU: python train.py trainer=ddp trainer.devices=4
defaults:
  - default
accelerator: gpu
devices: 4
strategy: ddp
sync_batchnorm: false
precision: bf16-mixed
