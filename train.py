"""Train a confidence-aware depth model: ``python train.py [overrides]`` (see README)."""

from omegaconf import DictConfig

from cmde.config import hydra_main
from cmde.train import TrainConfig, train


@hydra_main("train", TrainConfig)
def main(cfg: DictConfig) -> float | None:
    return train(cfg)


if __name__ == "__main__":
    main()
