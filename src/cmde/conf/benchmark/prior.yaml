# @package data.prepare.benchmark
# The prior's synthetic domain (conf/prior/default.yaml): the stand-in for the pretraining data of
# Depth Anything, trained on its exact depth. Disjoint from every benchmark — generator seed
# 1000 + prior.seed, one rendering per prior (the benchmarks use 0, 1, 2) — and unlike them: other tissue palettes and textures, a wider
# range of focal lengths and depths, 0–4 instruments of other sizes, and no smoke, fluid or lens
# artifacts (only highlights, noise, a little blur and exposure).
defaults:
  - default@_here_
  - _self_

sequences: 66        # 64 train × 8 frames, 2 validate
frames: 8
width: 256
height: 192
seed: ${cmde.sum:1000,${oc.select:prior.seed,0}}
depth_range: [20.0, 180.0]
val_sequences: 2
test_sequences: 0
min_instruments: 0
max_instruments: 4
instrument_radius: [1.5, 5.0]
focal: 0.7
focal_spread: 0.3
tissue_colours: [[0.70, 0.42, 0.38], [0.86, 0.52, 0.40], [0.62, 0.34, 0.44], [0.78, 0.62, 0.52], [0.55, 0.40, 0.30]]
texture_scale: 0.6
texture_contrast: 0.35
artifacts:
  specular: 0.5
  smoke: 0.0
  motion_blur: 0.1
  defocus: 0.1
  smudge: 0.0
  exposure: 0.1
  noise: 0.5
  fluid: 0.0
