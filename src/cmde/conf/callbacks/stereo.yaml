# cmde-train-stereo: the shared callbacks. checkpoints/ keeps last.ckpt (to resume) and
# the Lightning checkpoint with the lowest validation EPE; member.pth holds the final weights.
defaults:
  - default

checkpoint:
  filename: "step{step:06d}"
  monitor: val/epe
