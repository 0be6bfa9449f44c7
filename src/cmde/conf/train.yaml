# python train.py                                  synthetic benchmark, CPU scale, minutes
# python train.py -m model.ch=true,false loss.cal=true,false     the CH × CAL grid (= sweep=ablation)
defaults:
  - paths: default
  - hydra: default
  - data: synthetic
  - benchmark: null        # the synthetic benchmark to generate: benchmark=wild (conf/benchmark/, into data.prepare.benchmark)
  - ensemble: sgbm          # labels + confidence of generated data (data.prepare.ensemble)
  - label_confidence: default
  - prior: default          # the recipe of model.pretrained=prior (cmde.training.prior; built once, cached)
  - model: depth_anything
  - loss: default
  - optimizer: adamw
  - trainer: default
  - logger: tensorboard
  - callbacks: default
  - _self_
  - sweep: null            # a study's grid: python train.py -m sweep=ablation (conf/sweep/)
  - experiment: null       # the scale of every run, after the sweep's: experiment=smoke sweep=ablation is a smoke grid
  - arm: null              # one arm of the regime study (conf/arm/, sweep=regime)
  - debug: null

task_name: train
data:
  confidence: ${label_confidence}     # the run's P_c rule (σ, W_ref) goes to the readers
  seed: ${seed}                 # the training order and every augmentation follow from it
seed: 42
test: true                      # test the best checkpoint after training
test_last: false                # also test the last weights (test_last/*, depth metrics; the studies' sweeps do)
calibrate: true                 # fit the confidence head's post-hoc calibration and the depth intervals on val (cmde.training.calibration, cmde.training.depth_intervals)
intervals:                      # depth ± q mm, split-conformal on val (calibrate=true), measured on test (test/pi90/…)
  alphas: [0.05, 0.1, 0.2]      # the miscoverages fitted: cmde-predict intervals=true alpha=… takes one of them
  bins: 10                      # confidence bins of equal count (a model without a confidence head: one)
video_metrics: true             # the synthetic benchmark's test sequences in order: TAE, flicker (cmde.training.sequences)
memorisation: true              # the share of the training frames' wrong labels each tested model learnt (needs their true depth)
build_prior: false              # experiment=prior: store this run as the prior (cmde.training.prior)
ckpt_path: null                 # resume: 'last' (this run directory's checkpoints/last.ckpt, if any) or a path
optimized_metric: val/are       # returned to Hydra sweepers
study:                          # which arm of a study this run is: set by conf/arm/*.yaml (arm=…), recorded in metrics.json
  arm: null                     # an ASCII id (B, C, C_cal, …): cmde-report groups runs by it
  arm_name: null                # what the arm is, as the report's tables show it
  only_seed: null               # an arm no seed changes runs at this seed only; other seeds' jobs are skipped
