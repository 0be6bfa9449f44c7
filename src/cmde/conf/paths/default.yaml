# All run outputs live under logs/ (git-ignored). Override e.g. paths.log_dir=/scratch/$USER/cmde.
root_dir: ${cmde.root:}
log_dir: ${paths.root_dir}/logs
cache_dir: ${paths.log_dir}/cache   # generated data: the synthetic benchmark and its sidecars
data_dir: ${paths.root_dir}/data    # where real datasets are looked for by default
output_dir: ${hydra:runtime.output_dir}   # this run's folder (metrics.json, tensorboard/, checkpoints/)
