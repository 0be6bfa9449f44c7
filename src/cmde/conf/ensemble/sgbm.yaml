# K = 5 OpenCV SGBM members that differ in block size, smoothness penalties and mode.
# Their disagreement is the ensemble's disparity variance (cmde.stereo.ensemble for the rule).
_target_: cmde.stereo.ensemble.Ensemble
_convert_: all              # members arrive as plain objects, not OmegaConf nodes
min_members: 3              # fewer answers at a pixel → no label there, P_c = 0 (how fewer than K
                            # answers lower P_c: label_confidence.missing)
members:
  - {_target_: cmde.stereo.sgbm.SGBM, block_size: 3, p1: 8, p2: 32}
  - {_target_: cmde.stereo.sgbm.SGBM, block_size: 5, p1: 8, p2: 32, mode: 3way}
  - {_target_: cmde.stereo.sgbm.SGBM, block_size: 7, p1: 4, p2: 48}
  - {_target_: cmde.stereo.sgbm.SGBM, block_size: 9, p1: 8, p2: 64, uniqueness: 5}
  - {_target_: cmde.stereo.sgbm.SGBM, block_size: 11, p1: 8, p2: 48, uniqueness: 15}
