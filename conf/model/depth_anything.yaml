# DAv1 (DINOv2 ViT via timm + DPT) with the paper's confidence head; cmde.module.DepthModule.
_target_: cmde.module.DepthModule
encoder: tiny          # tiny (CPU) | vits | vitb | vitl
ch: true               # confidence head (BCE against P_c)
output: metric         # depth = max_depth · sigmoid(x), mm
max_depth: ${data.reader.max_depth}
min_depth: ${data.reader.min_depth}
lr: 3.0e-4             # from scratch on CPU; the paper fine-tunes at 1e-5 (experiment=paper)
weight_decay: 0.01
pct_start: 0.01        # OneCycleLR: linear warm-up over the first 1% of steps
panels: 4              # image panels per validation epoch
loss: ${loss}
