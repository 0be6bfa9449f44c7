"""``cmde-synth out=DIR [benchmark=wild] [sequences=4 frames=50 width=320 height=256 seed=0 …]``."""

from dataclasses import asdict, dataclass

from cmde.config.runner import Paths, hydra_main
from cmde.config.values import PositiveInt
from cmde.synth import SynthConfig


@dataclass(kw_only=True)
class SynthCommand(SynthConfig):
    """``conf/synth.yaml``: the benchmark's keys (``benchmark=…``'s file, ``conf/benchmark/``) and
    the command's own (their values are the YAML's)."""

    task_name: str
    paths: Paths
    out: str
    workers: PositiveInt
    overwrite: bool


# synth.yaml places the benchmark at the top (its files' package is data.prepare.benchmark, as
# training reads them): benchmark=wild names that defaults entry
@hydra_main("synth", SynthCommand, aliases={"benchmark": "benchmark@_global_"})
def main(cfg: SynthCommand) -> None:
    from cmde.synth import ensure_benchmark

    synth = SynthConfig.from_dict(asdict(cfg))
    made = ensure_benchmark(cfg.out, synth, workers=cfg.workers, rebuild=cfg.overwrite)
    print(f"{'wrote' if made else 'up to date:'} {cfg.out} ({synth.sequences} sequences × {synth.frames} frames)")


if __name__ == "__main__":
    main()
