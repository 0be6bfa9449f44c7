"""Dataset reader throughput beside the training step it feeds.

    python benchmarks/bench_readers.py [--out benchmarks/results/readers.json] [--frames 24]
        [--width 640] [--height 480] [--workers 2] [--batch-size 4]

A Hamlyn-layout fixture (rendered by the synthetic generator, written as JPEG views, uint16
depth and text calibration) gets SGBM sidecars; then the ``data=hamlyn`` DataModule's training
loader (its transforms, P_c from the sidecars, collate) is timed over two epochs with
``--workers`` processes, and the smoke model (``experiment=smoke``: tiny DAv1 with the
confidence head and CAL) is timed on the same batches: samples/s of each, so one sees whether
the readers keep the model fed on this machine.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import torch
from hydra.utils import instantiate

from cmde import files
from cmde.config.runner import compose
from cmde.synth import SynthConfig, generate
from cmde.training.derived_data import write_sidecars

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import layouts  # noqa: E402  (the tests' writer of the real layouts)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="benchmarks/results/readers.json")
    parser.add_argument("--frames", type=int, default=24, help="frames per sequence (2 sequences)")
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--batch-size", type=int, default=4)
    args = parser.parse_args()
    results = {
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "torch_threads": torch.get_num_threads()},
        "size": [args.width, args.height],
        "workers": args.workers,
        "batch_size": args.batch_size,
    }
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        layouts.SIZE = (args.width, args.height)
        bench = generate(
            tmp / "bench",
            SynthConfig(
                sequences=2, frames=args.frames, width=args.width, height=args.height, val_sequences=0, test_sequences=0
            ),
            workers=2,
        )
        root = layouts.hamlyn(bench, tmp / "hamlyn", numbers=(5, 6), nested=(), four_columns=())
        cfg = compose(
            "train",
            [
                "experiment=smoke",
                "data=hamlyn",
                f"data.root={root}",
                f"data.sidecar_root={tmp / 'sidecars'}",
                "data.reader.splits.val=[rectified06]",
                "data.reader.splits.test=[rectified06]",
                f"data.num_workers={args.workers}",
                f"data.batch_size={args.batch_size}",
            ],
        )
        datamodule = instantiate(cfg.data)
        start = time.perf_counter()
        write_sidecars(datamodule.make_reader("all"), instantiate(cfg.ensemble), trainer={"accelerator": "cpu"})
        results["sidecars_s"] = time.perf_counter() - start
        loader = datamodule.train_dataloader()
        batches, samples, start = [], 0, None
        for epoch in range(2):  # the first epoch starts the workers; time the second
            if epoch == 1:
                start = time.perf_counter()
            for batch in loader:
                samples += len(batch["image"]) if epoch == 1 else 0
                batches.append(batch)
        results["reader_samples_per_s"] = samples / (time.perf_counter() - start)
        results["sample_size"] = list(batches[0]["image"].shape[-2:])

        module = instantiate(cfg.model)
        optimizer = torch.optim.AdamW(module.parameters(), lr=1e-4)

        def step(batch: dict) -> None:
            optimizer.zero_grad()
            module.loss(module(batch["image"]), batch)["loss"].backward()
            optimizer.step()

        step(batches[0])
        start = time.perf_counter()
        for batch in batches[:8]:
            step(batch)
        seconds = time.perf_counter() - start
        results["train_steps_per_s"] = len(batches[:8]) / seconds
        results["train_samples_per_s"] = sum(len(b["image"]) for b in batches[:8]) / seconds
        results["reader_keeps_up"] = results["reader_samples_per_s"] >= results["train_samples_per_s"]
    files.write_json(args.out, results)
    print(results)


if __name__ == "__main__":
    main()
