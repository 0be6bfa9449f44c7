"""``cmde-report DIR [DIR ...] [--out DIR] [--checkpoint best|last]``: the paper's tables and plots
from runs (what it writes: :mod:`cmde.studies.report`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from cmde.config.runner import exit_with_error, user_message
from cmde.core.errors import UserError
from cmde.studies.report import report
from cmde.studies.runs import CHECKPOINTS


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="cmde-report", description="The paper's tables and plots from runs.")
    parser.add_argument("dirs", nargs="+", type=Path, metavar="DIR", help="a multirun folder or a single run")
    parser.add_argument("--out", type=Path, help="the report's folder (default: DIR/report, DIR/report-last)")
    parser.add_argument(
        "--checkpoint",
        choices=CHECKPOINTS,
        default="best",
        help="each job's best checkpoint by val/are, or its last weights (test_last)",
    )
    args = parser.parse_args(argv)
    try:
        text, out = report(args.dirs, args.out, args.checkpoint)
    except UserError as err:
        exit_with_error(user_message(err))
    print(text)
    print(f"written to {out}")


if __name__ == "__main__":
    main()
