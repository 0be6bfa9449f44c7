# Multi-GPU DDP inside a SLURM job (hydra/launcher=slurm_ddp): SLURM starts one process per
# GPU; the job's resubmission is left to submitit, so Lightning does not requeue it itself.
defaults:
  - ddp

plugins:
  - _target_: lightning.pytorch.plugins.environments.SLURMEnvironment
    auto_requeue: false
