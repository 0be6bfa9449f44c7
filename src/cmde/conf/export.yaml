# cmde-export ckpt=PATH format=onnx [out=FILE]
defaults:
  - paths: default
  - hydra: default
  - _self_

task_name: export
ckpt: ???              # a cmde checkpoint or an official depth_anything_vit*14.pth
format: onnx
out: null              # null: the checkpoint's path with .onnx
check_sizes: [[196, 252], [266, 350]]   # H, W (multiples of 14) checked against PyTorch with onnxruntime
tolerance: 1.0e-4      # largest allowed |ONNX − PyTorch|: depth relative to its range, confidence absolute
