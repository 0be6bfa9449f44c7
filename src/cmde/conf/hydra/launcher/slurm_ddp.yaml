# @package hydra.launcher
# Each multirun job as one SLURM job of trainer.devices GPUs on one node, one task per GPU
# (Lightning's DDP reads SLURM's variables). Needs the slurm extra: pip install -e ".[slurm]".
#   python train.py -m sweep=ablation hydra/launcher=slurm_ddp \
#       trainer=slurm_ddp trainer.devices=4 hydra.launcher.partition=<partition> ckpt_path=last
# A job that hits its time limit or is pre-empted is resubmitted (max_num_timeout) into the
# same job folder, and ckpt_path=last resumes it from checkpoints/last.ckpt.
defaults:
  - submitit_slurm

nodes: 1
tasks_per_node: ${trainer.devices}
gpus_per_node: ${trainer.devices}
cpus_per_task: 8
mem_gb: 64
timeout_min: 1440
max_num_timeout: 5
