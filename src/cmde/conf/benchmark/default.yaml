# The synthetic surgical stereo benchmark (cmde.synth.SynthConfig). Every value is part of the
# cache key: change one and the benchmark (and its sidecars) is rebuilt on next use.
sequences: 8         # splits are taken from the end: train 0–1, val 2, test 3–7
frames: 50
width: 320
height: 256
seed: 0
supersample: 2      # rays per pixel side for anti-aliased colour
depth_range: [30.0, 150.0]
max_instruments: 2
val_sequences: 1
test_sequences: 5    # 250 test frames, so a study's numbers do not hang on one sequence's scenes
smoke_layers: 8      # slabs of the smoke volume (cmde.synth.smoke)
artifacts:          # per-frame probability of each artifact
  specular: 0.5
  smoke: 0.25
  motion_blur: 0.15
  defocus: 0.15
  smudge: 0.15
  exposure: 0.15
  noise: 0.5
