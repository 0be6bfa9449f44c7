# The prior (cmde.training.prior.PriorRecipe): the stand-in for Depth Anything's pretraining — the CPU model
# trained on the exact depth of its own synthetic domain (conf/benchmark/prior.yaml). This node is
# the cache key of logs/cache/prior/<digest>/: change a value and the next model.pretrained=prior
# builds another prior (python train.py experiment=prior builds it without fine-tuning anything).
defaults:
  - /benchmark@benchmark: prior
  - _self_

encoder: tiny
epochs: 28             # over the domain's 512 training frames: 3584 steps; the build took 30 min on 2 CPU cores
batch_size: 4
lr: 5.0e-4             # OneCycleLR's peak, 1 % linear warm-up
seed: 0               # the training seed, and the domain's rendering (generator seed 1000 + seed): prior.seed=0,1,2 are three priors
