# @package data.prepare.benchmark
# The default benchmark with non-rigid tissue (cmde.synth.deform): breathing at 0.2–0.3 Hz by 1–3 mm,
# two vessels' pulse at 1–1.5 Hz by 0.2–0.5 mm, and one instrument that presses the tissue in by
# 1–3 mm every 2–4 s; the motion timed at 25 frames/s, and the exact forward flow of every frame
# written (gt_flow/, KITTI's 16-bit PNG), so that the flow and the temporal metrics can be measured
# against the truth. The rigid benchmarks are not changed by it.
#   python train.py benchmark=deforming …      cmde-synth benchmark=deforming out=DIR
defaults:
  - default@_here_
  - _self_

gt_flow: true
deform:
  breathing_mm: [1.0, 3.0]
  breathing_hz: [0.2, 0.3]
  pulse_mm: [0.2, 0.5]
  pulse_hz: [1.0, 1.5]
  push_mm: [1.0, 3.0]
  fps: 25.0
