# python -m cmde.stereo.train: the shared callbacks, keeping the member with the lowest EPE
defaults:
  - default

checkpoint:
  filename: "step{step:06d}"
  monitor: val/epe
