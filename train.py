"""Train a confidence-aware depth model: ``python train.py [overrides]`` (see README)."""

from omegaconf import DictConfig

from cmde.config import hydra_main


@hydra_main("train")
def main(cfg: DictConfig) -> float | None:
    from cmde.train import train

    return train(cfg)


if __name__ == "__main__":
    main()
