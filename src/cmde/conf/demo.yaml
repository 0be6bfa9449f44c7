# cmde-demo ckpt=PATH|hf://… [port=7860] [share=false]    a local page to try a checkpoint on
defaults:
  - paths: default
  - hydra: default
  - _self_

task_name: demo
ckpt: ???             # anything cmde.load takes: a cmde checkpoint or export, an official or Hugging Face model
port: 7860
host: 127.0.0.1       # 0.0.0.0 serves the machine's network too
share: false          # true: a public gradio.live link as well (Gradio's share servers)
device: auto          # auto (cuda if available) | cpu | cuda
max_video_frames: 300 # a longer video is refused in the page (cmde-predict takes any length)
fov: 70.0             # degrees, horizontal: the pinhole camera of the point cloud
