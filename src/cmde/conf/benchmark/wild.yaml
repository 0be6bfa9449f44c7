# @package data.prepare.benchmark
# A StereoKP-like target (docs/science.md §1): many short sequences, as the paper's 57 in-the-wild
# videos, and the artifacts it names at in-the-wild rates — smoke, specular highlights on wet
# tissue and metal, blood / fluid films, motion blur from fast camera motion, instruments that
# occlude the tissue. Its values were fixed from label statistics alone (cmde-label-quality),
# before any model was trained on it.
#   python train.py benchmark=wild …        (experiment=wild: the regime study's runs)
defaults:
  - default@_here_
  - _self_

sequences: 74        # 24 train × 8 frames, 25 validate (200 frames), 25 test (200 frames)
frames: 8
width: 256
height: 192
val_sequences: 25
test_sequences: 25
min_instruments: 1
max_instruments: 3
instrument_radius: [2.5, 5.0]
motion_blur_px: [8.0, 20.0]
specular_exponent: 1000.0   # broader highlights on wet tissue: about 2 % of the pixels of a frame with highlights
artifacts:
  specular: 0.8
  smoke: 0.4
  motion_blur: 0.3
  defocus: 0.15
  smudge: 0.15
  exposure: 0.15
  noise: 0.7
  fluid: 0.4
