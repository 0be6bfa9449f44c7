# DAv1 (DINOv2 ViT via timm + DPT) with the paper's confidence head; cmde.training.depth_module.DepthModule.
_target_: cmde.training.depth_module.DepthModule
encoder: tiny          # tiny (CPU) | vits | vitb | vitl
ch: true               # confidence head (BCE against P_c)
ch_detach: false       # true: the head's BCE trains the head only, not the shared decoder (docs/science.md §5)
variance_head: false   # a learned variance of log depth (log σ² per pixel), trained by loss.robust=gnll
head_dropout: 0.0      # dropout in the DPT decoder (MC dropout: 0.1, arm=mc_dropout)
output: metric         # metric (mm) | relative (official inverse-depth head)
max_depth: ${data.depth_range.1}     # metric output: depth = max_depth · sigmoid(x), mm
depth_range: ${data.depth_range}     # evaluation range, mm
alignment: median      # per-image alignment before ARE/δ1: median | scale_shift | none
pretrained: null       # weights to fine-tune from: official .pth, transformers folder / .safetensors, hf://<repo_id>
version: null          # 1 | 2 (Depth Anything V1 / V2); null: as the pretrained file declares, else 1
position_rule: null    # dinov2 | transformers (position-embedding resize); null: as the pretrained file's layout
finetune: full         # full (the paper's) | lora (adapters in the encoder) | frozen_encoder; decoder and head train in all
lora:                  # with finetune=lora (peft): W x + alpha/rank · B A x in each block's projections
  rank: 8
  alpha: 16.0
  dropout: 0.0
  target_modules: [attn.qkv, attn.proj, mlp.fc1, mlp.fc2]
  decoder: false       # true: adapters in the decoder's convolutions too (fewest trainable parameters)
grad_checkpointing: false  # recompute encoder activations in the backward pass: less memory, slower, same weights
lr: 3.0e-4             # OneCycleLR's peak; from scratch on CPU; the paper fine-tunes at 1e-5 (experiment=paper)
optimizer: ${optimizer}   # conf/optimizer: adamw | sgd, called with the trainable parameters and lr
pct_start: 0.01        # OneCycleLR: linear warm-up over the first 1% of steps
panels: 4              # image panels per validation epoch
fit_metrics: depth     # the validation inside fit: depth (ARE/δ1, regions, keypoints) | all (+ confidence metrics, slower)
compile: false         # torch.compile the network's forward (measure first: benchmarks/bench_speed.py --compile)
channels_last: false   # channels-last convolutions (benchmarks/bench_speed.py --channels-last)
loss: ${loss}
