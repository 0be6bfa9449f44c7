# Several datasets at once (cmde.data.mix.MixDataModule):   python train.py data=mix
# Members are whole data configs under data.members; choose them on the command line:
#   python train.py data=mix '~data.members.synthetic_small' \
#       +data@data.members.hamlyn=hamlyn data.members.hamlyn.root=/data/hamlyn +data.weights.hamlyn=2
# Training draws from the members in proportion to data.weights (default 1 each); validation
# and test run each member on its own (val/<member>/*) and all together (val/*).
defaults:
  - synthetic@members.synthetic
  - synthetic_smoke@members.synthetic_small
  - _self_

_target_: cmde.data.mix.MixDataModule
name: mix
weights: {}                 # member → relative sampling weight
train_crop: [224, 224]      # every training sample is resized (shorter side) and cropped to this
samples_per_epoch: null     # null: the members' training frames together
depth_range: ["${cmde.min_depth:${..members}}", "${cmde.max_depth:${..members}}"]   # mm: spans every member's
batch_size: 4
num_workers: 2
