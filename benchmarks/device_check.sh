#!/usr/bin/env bash
# The GPU check, as one script (sized for about 5 minutes on one H100; not yet run on one):
# a CUDA training step in bf16 autocast (DAv1 + confidence head, and a GMStereo member), the
# UniMatch ensemble's predict loop stacked and one by one, and the benchmarks with --device
# cuda. Results land in $OUT (default benchmarks/results/device/): JSON per benchmark, one log.
#
# On a machine with torch, lightning, timm, torchmetrics, opencv and tensorboard but no
# hydra-core / omegaconf, carry them as wheels in .whl/ (built here once, pure Python):
#   pip wheel --no-deps -w .whl hydra-core==1.3.2 omegaconf==2.3.0 antlr4-python3-runtime==4.9.3
set -euo pipefail
OUT=${OUT:-benchmarks/results/device}
mkdir -p "$OUT"
if ! python3 -c "import hydra, omegaconf" 2>/dev/null; then
    ls .whl/*.whl >/dev/null 2>&1 || { echo "device_check: hydra-core/omegaconf missing and no .whl/ (see the header)"; exit 2; }
    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .whl/*.whl
    export PYTHONPATH=/tmp/site
fi
export PYTHONPATH=$PWD/src${PYTHONPATH:+:$PYTHONPATH} PYTHONUNBUFFERED=1
LOG=$OUT/device_check.log
exec > >(tee "$LOG") 2>&1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
python3 -c "import torch, lightning, timm; print('torch', torch.__version__, 'lightning', lightning.__version__, 'timm', timm.__version__)"
logs=$(mktemp -d)

echo "== 1. training steps on CUDA in bf16 autocast (trainer=gpu: precision bf16-mixed)"
python3 train.py experiment=smoke trainer=gpu paths.log_dir="$logs" trainer.enable_progress_bar=false
python3 -m cmde.stereo.train trainer.accelerator=gpu trainer.precision=bf16-mixed trainer.max_steps=20 \
    trainer.val_check_interval=10 trainer.enable_progress_bar=false paths.log_dir="$logs" \
    stereo_data.augment.crop=[96,160] data.prepare.benchmark.sequences=3 data.prepare.benchmark.frames=4 \
    data.prepare.benchmark.width=192 data.prepare.benchmark.height=128 \
    data.root='${paths.cache_dir}/tiny' data.sidecar_root='${paths.cache_dir}/sidecars/tiny'
python3 -c "import json, sys; [print(f, {k: v for k, v in json.load(open(f)).items() if k != 'config'}) for f in sys.argv[1:]]" \
    "$logs"/train*/runs/*/metrics.json

echo "== 2. UniMatch ensemble predict loop (Lightning, sidecars), stacked vs one by one"
python3 benchmarks/bench_predict.py --out "$OUT/predict.json" --config scale2-regrefine3 --size 384x480 \
    --frames 32 --batch-size 4

echo "== 3. benchmarks"
python3 benchmarks/bench_ensemble.py --device cuda --repeat 10 --size 384x480 --out "$OUT/ensemble_scale1.json"
python3 benchmarks/bench_ensemble.py --device cuda --repeat 10 --size 384x480 --config scale2-regrefine3 \
    --out "$OUT/ensemble_regrefine3.json"
python3 benchmarks/bench_depth_anything.py --device cuda --runs 20 --warmup 5 --out "$OUT/depth_anything_fp32.json"
python3 benchmarks/bench_depth_anything.py --device cuda --bf16 --runs 20 --warmup 5 --out "$OUT/depth_anything_bf16.json"
echo "device_check: done"
