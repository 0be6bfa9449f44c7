"""Train a confidence-aware depth model: ``python train.py [overrides]`` (see README)."""

from cmde.cli.train import main

if __name__ == "__main__":
    main()
