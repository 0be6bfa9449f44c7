"""``cmde-synth out=DIR sequences=4 frames=50 width=320 height=256 seed=0``."""

from dataclasses import dataclass

from omegaconf import DictConfig

from cmde.config.runner import Paths, hydra_main, to_dict
from cmde.config.values import PositiveInt
from cmde.synth import SynthConfig


@dataclass
class SynthCommand(SynthConfig):
    """``conf/synth.yaml``: the benchmark's keys and the command's own (never built)."""

    task_name: str = "synth"
    paths: Paths | None = None
    out: str = ""
    workers: PositiveInt = 2
    overwrite: bool = False


@hydra_main("synth", SynthCommand)
def main(cfg: DictConfig) -> None:
    from cmde.synth import ensure_benchmark

    synth = SynthConfig.from_dict(to_dict(cfg))
    made = ensure_benchmark(cfg.out, synth, workers=cfg.workers, rebuild=cfg.overwrite)
    print(f"{'wrote' if made else 'up to date:'} {cfg.out} ({synth.sequences} sequences × {synth.frames} frames)")


if __name__ == "__main__":
    main()
