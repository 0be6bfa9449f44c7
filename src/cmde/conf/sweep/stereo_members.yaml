# @package _global_
# K = 5 GMStereo (scale1) members from scratch, one per seed — the CPU stand-in for the paper's
# fine-tuned UniMatch ensemble (docs/science.md). They learn on a benchmark of their own (seed
# 100: other scenes, 4 sequences), never on the frames they will label, as a real ensemble is
# trained on other data than the videos it labels. CPU-sized: 64×96 crops, batch 4, 600 steps.
#   cmde-train-stereo -m sweep=stereo_members
#   cmde-sidecars ensemble=unimatch ensemble.checkpoints=[logs/stereo_members/multiruns/<time>/0/member.pth,...]
task_name: stereo_members
data:
  prepare:
    benchmark:              # 4 sequences (train 0–1, val 2, test 3), seed 100: other scenes
      seed: 100
      sequences: 4
      test_sequences: 1
stereo_data:
  augment:
    crop: [64, 96]
trainer:
  max_steps: 600
  val_check_interval: 200
  limit_val_batches: 10
hydra:
  sweeper:                  # 5 jobs
    params:
      seed: 0,1,2,3,4
