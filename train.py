"""Train a confidence-aware depth model: ``python train.py [overrides]`` (see README)."""

from cmde.train import main

if __name__ == "__main__":
    main()
