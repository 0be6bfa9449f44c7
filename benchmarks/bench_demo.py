"""How fast ``cmde-demo`` serves its page and answers one image.

    python benchmarks/bench_demo.py CKPT [--out benchmarks/results/demo.json] [--repeat 5]

* ``serve_s``: from starting ``cmde-demo ckpt=CKPT`` (a new interpreter) to the page answering
  HTTP, with its examples' cache empty (``first``: it renders the synthetic benchmark's frames
  and clip) and then filled (``cached``);
* ``image_round_trip_s``: one 320×256 frame through the served page with ``gradio_client``
  (upload, predict, every output back), median and all of ``--repeat`` calls after one warm-up.

Runs on whatever this machine is; writes one JSON file.
"""

from __future__ import annotations

import argparse
import json
import platform
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import cv2
import numpy as np


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def serve(ckpt: str, logs: Path) -> tuple[subprocess.Popen, int, float]:
    """``cmde-demo`` started; (the process, its port, seconds until the page answered)."""
    port = free_port()
    start = time.perf_counter()
    cmd = [sys.executable, "-m", "cmde.cli.demo", f"ckpt={ckpt}", f"port={port}", f"paths.log_dir={logs}"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    while True:
        if proc.poll() is not None:
            raise SystemExit(f"cmde-demo stopped: {proc.stderr.read()[-2000:]}")
        try:
            urllib.request.urlopen(f"http://127.0.0.1:{port}", timeout=1).read()
            return proc, port, time.perf_counter() - start
        except OSError:
            time.sleep(0.05)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("ckpt", help="a checkpoint cmde.load takes, e.g. a smoke run's best .ckpt")
    parser.add_argument("--out", default="benchmarks/results/demo.json")
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    from gradio_client import Client, handle_file

    result: dict = {"machine": platform.processor() or platform.machine(), "ckpt": args.ckpt, "serve_s": {}}
    with tempfile.TemporaryDirectory() as tmp:
        logs = Path(tmp) / "logs"
        for run in ("first", "cached"):
            proc, port, seconds = serve(args.ckpt, logs)
            result["serve_s"][run] = round(seconds, 2)
            if run == "first":
                proc.terminate()
                proc.wait(timeout=60)
        frame = Path(tmp) / "frame.png"
        rgb = cv2.imread(str(next((logs / "cache" / "demo" / "synthetic" / "seq_000" / "left").glob("*.png"))))
        cv2.imwrite(str(frame), cv2.resize(rgb, (320, 256)))
        client = Client(f"http://127.0.0.1:{port}", verbose=False)
        times = []
        for _ in range(args.repeat + 1):
            start = time.perf_counter()
            client.predict(handle_file(str(frame)), 0.5, "image", api_name="/predict")
            times.append(time.perf_counter() - start)
        proc.terminate()
        proc.wait(timeout=60)
    result["image_round_trip_s"] = {
        "median": round(statistics.median(times[1:]), 3),
        "all": np.round(times, 3).tolist(),
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
