# @package _global_
# The paper's regime on a CPU (docs/science.md): every arm of the study × 5 training seeds on the
# wild benchmark, fine-tuned from the prior (experiment=wild). The arms (conf/arm/, each sets its
# study.arm): A zero_shot (the prior as it is), B baseline, C ca (CH + CAL), C_cal cal (CAL alone),
# D true_labelled (the true depth on the ensemble's labelled pixels: the ceiling), D_all true_all,
# E oracle (diagnostic), F shuffled (the control).
#   python train.py -m sweep=regime      (40 jobs; A, which no seed changes, runs at seed 0 only: 4 skipped)
#   python train.py -m sweep=regime arm=baseline,ca,true_labelled data.prepare.benchmark.seed=1,2   (30 jobs)
#   cmde-report logs/regime/multiruns/<time> [<time> …] --checkpoint last   (the regime gate, G and the
#   controls; the last weights are the less noisy choice, docs/science.md R8; without the flag: the best checkpoint)
defaults:
  - /experiment/wild

task_name: regime
hydra:
  sweeper:                  # 40 jobs
    params:
      arm: zero_shot,baseline,ca,cal,true_labelled,true_all,oracle,shuffled
      seed: 0,1,2,3,4
