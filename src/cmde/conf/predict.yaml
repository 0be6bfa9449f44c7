# cmde-predict ckpt=PATH input=IMAGE|DIR|VIDEO|CAMERA|URL [out=DIR] [stream=true latency_budget_ms=MS]
defaults:
  - paths: default
  - hydra: default
  - _self_

task_name: predict
ckpt: ???             # anything cmde.load takes: a cmde checkpoint or export, an official or Hugging Face model
input: ???            # an image, a folder of images, a video, a camera's index (0) or a stream URL (rtsp://, http://)
out: ${paths.output_dir}
batch_size: 4
size: null            # the model input's shorter side (multiples of 14); null: the frame's size (518 for official)
depth_png_scale: 10   # metric depth PNGs store round(depth_mm · 10): 0.1 mm units
fps: null             # the output video's frame rate; null: the input's
device: auto          # auto (cuda if available) | cpu | cuda
temporal: null        # stabilise a video online along the optical flow; null: on for a video, off for images
memory: 0.9           # the stabiliser's weight of the past, in [0, 1) (docs/science.md §8)
pointcloud: false     # a coloured PLY per frame (pointcloud/<name>.ply, metric models; pip install 'cmde[viz]')
min_confidence: 0.0   # leave out of the point cloud the points whose P̂ is lower
camera: null          # a camera file (K) for the point cloud; null: a pinhole camera of field of view fov
fov: 70.0             # degrees, horizontal, when no camera is given
viewer: none          # rerun: one <input>.rrd recording (rerun <input>.rrd) of the frames in 2D and 3D; live too with stream=true
rerun_url: null       # viewer=rerun, stream=true: the running viewer to send to (rerun+http://HOST:9876/proxy); null: spawn one
video_format: mp4     # the side-by-side video: mp4 (mp4v, for players) | webm (VP8, plays in browsers)
intervals: false      # depth ± q mm: interval/<name>.png (16-bit, as depth) and the PLY's interval_mm (a checkpoint with intervals)
alpha: 0.1            # the intervals' miscoverage: q holds the truth for (1 − alpha) of the pixels (one the checkpoint fitted)
save_png: true        # the per-frame PNGs (false: only the video, predict.json and, for a stream, frames.csv)
stream: null          # frames as they arrive, one at a time, with latencies (frames.csv); null: on for a camera or URL
latency_budget_ms: null  # stream: drop a frame that would be later than this while a newer one waits; null: keep all
