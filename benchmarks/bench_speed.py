"""Speed against this machine's limit: how close cmde's hot paths come to the fp32 matmul peak.

    python benchmarks/bench_speed.py [--out benchmarks/results/speed.json] [--encoders tiny vits vitb]
        [--runs 5] [--warmup 2] [--threads N] [--loader-batches 100] [--compile] [--channels-last]

* ``peak``: the best fp32 GFLOP/s of a 2048³ ``torch.mm`` (the roof every other number is a
  fraction of);
* ``models``: per encoder, random weights, the default training input (batch ``data.batch_size``
  at the default benchmark's size, rounded to 14) with the confidence head: FLOPs of a forward
  and of a training step (forward + loss + backward + AdamW), counted by
  ``torch.utils.flop_counter``; their median/min seconds; GFLOP/s and the share of the peak; the
  DPT decoder's share of the forward time (timed by hooks);
* ``loader``: the default ``data=synthetic`` training loader (its workers) in samples/s, beside
  the default model's training samples/s; the loader should stay ≥ 10× ahead;
* ``validation``: one validation batch: the model's forward vs the metric updates
  (``StageMetrics.update``), as the metrics' share of a validation step;
* with ``--compile`` / ``--channels-last``: the tiny model's training step under
  ``torch.compile`` / channels-last memory format, against eager.

Run it on an idle machine: every number is a rate of this machine as it is.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from pathlib import Path

import torch
from hydra.utils import instantiate
from torch.utils.flop_counter import FlopCounterMode

from cmde import files
from cmde.config.runner import compose
from cmde.training.depth_module import DepthModule
from cmde.training.stage_metrics import StageMetrics


def timed(fn, runs: int, warmup: int) -> dict[str, float]:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return {"median_s": statistics.median(times), "min_s": min(times)}


def matmul_peak(runs: int) -> float:
    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    t = timed(lambda: torch.mm(a, b), runs, 2)["min_s"]
    return 2 * 2048**3 / t / 1e9


def flops(fn) -> float:
    with FlopCounterMode(display=False) as counter:
        fn()
    return float(counter.get_total_flops())


def synthetic_batch(batch: int, h: int, w: int) -> dict:
    """A validation batch with what the benchmark's batches carry: a label off the true depth by a few
    percent, the ensemble's P_c, artifact region bits."""
    g = torch.Generator().manual_seed(0)
    true = 30 + 120 * torch.rand(batch, 1, h, w, generator=g)
    return {
        "image": torch.rand(batch, 3, h, w, generator=g),
        "eval_depth": true,
        "depth": true * (1 + 0.05 * torch.randn(true.shape, generator=g)),
        "valid": torch.ones(batch, 1, h, w, dtype=torch.bool),
        "confidence": torch.rand(batch, 1, h, w, generator=g),
        "ensemble": torch.ones(batch, dtype=torch.bool),
        "regions": torch.randint(0, 256, (batch, 1, h, w), generator=g, dtype=torch.int16),
    }


def model_rates(encoder: str, cfg, shape: tuple[int, int, int], args, peak: float) -> dict:
    torch.manual_seed(0)
    module = DepthModule(
        loss=instantiate(cfg.loss),
        encoder=encoder,
        ch=True,
        max_depth=float(cfg.model.max_depth),
        depth_range=tuple(cfg.model.depth_range),
    )
    net, loss = module.net, module.loss
    batch = synthetic_batch(*shape)
    if args.channels_last:
        net = net.to(memory_format=torch.channels_last)
        batch["image"] = batch["image"].contiguous(memory_format=torch.channels_last)
    optimizer = torch.optim.AdamW(net.parameters(), lr=1e-5)
    run = torch.compile(net) if args.compile else net

    def forward():
        with torch.no_grad():
            run(batch["image"])

    def step():
        optimizer.zero_grad(set_to_none=True)
        loss(run(batch["image"]), batch)["loss"].backward()
        optimizer.step()

    net.eval()
    forward_flops = flops(forward)
    decoder = []
    pre = net.depth_head.register_forward_pre_hook(lambda *a: decoder.append(-time.perf_counter()))
    post = net.depth_head.register_forward_hook(lambda *a: decoder.append(decoder.pop() + time.perf_counter()))
    fwd = timed(forward, args.runs, args.warmup)
    pre.remove(), post.remove()
    net.train()
    step_flops = flops(step)
    train = timed(step, args.runs, args.warmup)
    samples = shape[0]
    return {
        "input": list(shape),
        "params_m": sum(p.numel() for p in net.parameters()) / 1e6,
        "forward": fwd
        | {
            "gflop": forward_flops / 1e9,
            "gflops_per_s": forward_flops / fwd["min_s"] / 1e9,
            "share_of_peak": forward_flops / fwd["min_s"] / 1e9 / peak,
            "decoder_share": statistics.median(decoder[args.warmup :]) / fwd["median_s"],
        },
        "train_step": train
        | {
            "gflop": step_flops / 1e9,
            "gflops_per_s": step_flops / train["min_s"] / 1e9,
            "share_of_peak": step_flops / train["min_s"] / 1e9 / peak,
            "samples_per_s": samples / train["median_s"],
        },
    }


def loader_rate(cfg, batches: int) -> dict:
    datamodule = instantiate(cfg.data)
    datamodule.prepare_data()
    datamodule.setup("fit")
    loader = datamodule.train_dataloader()
    it = iter(loader)
    next(it)  # workers started
    start, n = time.perf_counter(), 0
    for _ in range(batches):
        try:
            n += len(next(it)["image"])
        except StopIteration:
            it = iter(loader)
    return {
        "workers": loader.num_workers,
        "batch_size": loader.batch_size,
        "samples_per_s": n / (time.perf_counter() - start),
    }


def validation_share(cfg, shape: tuple[int, int, int], runs: int) -> dict:
    torch.manual_seed(0)
    module = DepthModule(
        loss=instantiate(cfg.loss),
        encoder=cfg.model.encoder,
        ch=True,
        max_depth=float(cfg.model.max_depth),
        depth_range=tuple(cfg.model.depth_range),
    ).eval()
    metrics = StageMetrics("val", *cfg.model.depth_range, cfg.model.alignment)
    batch = synthetic_batch(*shape)
    with torch.no_grad():
        out = module(batch["image"])
        forward = timed(lambda: module(batch["image"]), runs, 1)["median_s"]
        update = timed(lambda: metrics.update(out, batch), runs, 1)["median_s"]
    return {"forward_s": forward, "metrics_update_s": update, "metrics_share": update / (forward + update)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="benchmarks/results/speed.json")
    parser.add_argument("--encoders", nargs="+", default=["tiny", "vits", "vitb"])
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--loader-batches", type=int, default=100)
    parser.add_argument("--compile", action="store_true")
    parser.add_argument("--channels-last", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cfg = compose("train")
    bench = cfg.data.prepare.benchmark
    shape = (int(cfg.data.batch_size), round(bench.height / 14) * 14, round(bench.width / 14) * 14)
    peak = matmul_peak(args.runs)
    print(f"fp32 matmul peak: {peak:.1f} GFLOP/s ({args.threads} threads)")
    models = {}
    for encoder in args.encoders:
        models[encoder] = model_rates(encoder, cfg, shape, args, peak)
        f, t = models[encoder]["forward"], models[encoder]["train_step"]
        print(
            f"{encoder}: forward {f['gflops_per_s']:.1f} GFLOP/s ({100 * f['share_of_peak']:.0f} % of peak, decoder "
            f"{100 * f['decoder_share']:.0f} % of the time); training step {t['gflops_per_s']:.1f} GFLOP/s "
            f"({100 * t['share_of_peak']:.0f} %), {t['samples_per_s']:.2f} samples/s"
        )
    loader = loader_rate(cfg, args.loader_batches)
    train = models.get(cfg.model.encoder, {}).get("train_step", {}).get("samples_per_s")
    if train:
        loader["ahead_of_training"] = loader["samples_per_s"] / train
    print(
        f"loader: {loader['samples_per_s']:.1f} samples/s with {loader['workers']} workers"
        + (f", {loader['ahead_of_training']:.1f}× the training step" if train else "")
    )
    validation = validation_share(cfg, shape, args.runs)
    print(f"validation: metrics {100 * validation['metrics_share']:.0f} % of a validation step")
    result = {
        "machine": {
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "threads": args.threads,
            "torch": torch.__version__,
        },
        "options": {"compile": args.compile, "channels_last": args.channels_last},
        "peak_gflops_per_s": peak,
        "models": models,
        "loader": loader,
        "validation": validation,
    }
    files.write_json(Path(args.out), result)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
