# GMStereo members from checkpoints plus OpenCV SGBM members, in one ensemble:
#   cmde-sidecars data=<name> ensemble=mixed ensemble.checkpoints=[a.pth,b.pth,c.pth]
# GMStereo always answers; SGBM rejects pixels (how a rejection lowers P_c: label_confidence.missing).
defaults:
  - unimatch
  - _self_

_convert_: all              # members arrive as plain objects, not OmegaConf nodes
other_members:
  - {_target_: cmde.stereo.sgbm.SGBM, block_size: 5, p1: 8, p2: 32, mode: 3way}
  - {_target_: cmde.stereo.sgbm.SGBM, block_size: 9, p1: 8, p2: 64, uniqueness: 5}
