# A CI-sized synthetic benchmark (3 sequences × 4 frames, 128×96); experiment=smoke's default data.
defaults:
  - synthetic
  - _self_

prepare:
  benchmark:
    sequences: 3
    frames: 4
    width: 128
    height: 96
