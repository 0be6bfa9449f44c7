_target_: lightning.pytorch.Trainer
default_root_dir: ${paths.output_dir}
accelerator: auto
devices: 1
precision: 32-true
max_epochs: 10
log_every_n_steps: 10
check_val_every_n_epoch: 1
deterministic: false
enable_progress_bar: true
use_distributed_sampler: false   # cmde.data.sampling orders, resumes and shards the loaders itself
