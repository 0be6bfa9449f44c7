# @package data.prepare.benchmark
# The synthetic surgical stereo benchmark (cmde.synth.SynthConfig). Every value is part of the
# cache key: change one and the benchmark (and its sidecars) is rebuilt on next use.
sequences: 8         # splits are taken from the end: train 0–1, val 2, test 3–7
frames: 50
width: 320
height: 256
seed: 0
supersample: 2      # rays per pixel side for anti-aliased colour
depth_range: [30.0, 150.0]
min_instruments: 1   # instruments per sequence: min–max
max_instruments: 2
instrument_radius: [2.5, 4.0]   # mm
val_sequences: 1
test_sequences: 5    # 250 test frames, so a study's numbers do not hang on one sequence's scenes
smoke_layers: 8      # slabs of the smoke volume (cmde.synth.smoke)
focal: 0.8           # fx as a fraction of the width, per sequence × U(1 − focal_spread, 1 + focal_spread)
focal_spread: 0.05
tissue_colours: [[0.80, 0.30, 0.26]]   # linear RGB base colours of the tissue, one drawn per sequence
texture_scale: 1.0   # × the periods of the tissue's albedo detail and vessels
texture_contrast: 0.22   # relative amplitude of the albedo detail
motion_blur_px: [4.0, 10.0]   # kernel length at 320 px width
specular_exponent: 8000.0   # wet tissue's Blinn-Phong exponent (lower: broader highlights)
artifacts:          # per-frame probability of each artifact
  specular: 0.5
  smoke: 0.25
  motion_blur: 0.15
  defocus: 0.15
  smudge: 0.15
  exposure: 0.15
  noise: 0.5
  fluid: 0.0         # pools of blood / irrigation fluid on the tissue (16-bit masks when > 0)
