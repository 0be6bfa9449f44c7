"""``python -m cmde.synth out=DIR sequences=4 frames=50 width=320 height=256 seed=0``."""

from omegaconf import DictConfig

from cmde.config import hydra_main, to_dict


@hydra_main("synth")
def main(cfg: DictConfig) -> None:
    from cmde.synth import SynthConfig, ensure_benchmark

    synth = SynthConfig.from_dict(to_dict(cfg))
    made = ensure_benchmark(cfg.out, synth, workers=cfg.workers, rebuild=cfg.overwrite)
    print(f"{'wrote' if made else 'up to date:'} {cfg.out} ({synth.sequences} sequences × {synth.frames} frames)")


if __name__ == "__main__":
    main()
