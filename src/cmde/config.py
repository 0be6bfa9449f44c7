"""Hydra plumbing shared by every entry point: where ``conf/`` is, the ``cmde.*`` resolvers, and
the rule that only a :class:`~cmde.errors.UserError` becomes a one-line message."""

from __future__ import annotations

import functools
import os
import sys
from pathlib import Path
from typing import Any, Callable

from omegaconf import DictConfig, OmegaConf

from cmde.errors import ConfigError, UserError

ROOT = Path(__file__).resolve().parents[2]
CONFIG_DIR = Path(os.environ.get("CMDE_CONFIG_DIR", ROOT / "conf"))

if not OmegaConf.has_resolver("cmde.root"):
    OmegaConf.register_new_resolver("cmde.root", lambda: str(ROOT))


def hydra_main(config_name: str) -> Callable:
    """``@hydra.main`` bound to the project's ``conf/`` folder (Hydra 1.3 semantics, no chdir)."""
    import hydra

    if not (CONFIG_DIR / f"{config_name}.yaml").exists():
        raise ConfigError(f"{CONFIG_DIR / (config_name + '.yaml')} not found: cmde's entry points read "
                          "the conf/ folder of a source checkout (pip install -e .) or CMDE_CONFIG_DIR")

    def wrap(fn: Callable) -> Callable:
        @functools.wraps(fn)
        def clean_errors(cfg: DictConfig) -> Any:
            try:
                return fn(cfg)
            except Exception as err:
                cause = _user_error(err)
                if cause is None:
                    raise
                print(f"error: {cause}", file=sys.stderr)
                sys.exit(2)

        return hydra.main(version_base="1.3", config_path=str(CONFIG_DIR), config_name=config_name)(clean_errors)

    return wrap


def _user_error(err: BaseException | None) -> UserError | None:
    """The :class:`~cmde.errors.UserError` behind ``err``, or None for a bug (which keeps its
    traceback). Hydra wraps errors raised while instantiating a config in its own exception,
    with the original as ``__cause__``."""
    while err is not None:
        if isinstance(err, UserError):
            return err
        err = err.__cause__
    return None


def compose(config_name: str, overrides: list[str] | None = None) -> DictConfig:
    """The config an entry point would see, for tests and notebooks."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    with initialize_config_dir(version_base="1.3", config_dir=str(CONFIG_DIR)):
        return hydra_compose(config_name=config_name, overrides=overrides or [])


def to_dict(node: Any) -> Any:
    return OmegaConf.to_container(node, resolve=True) if isinstance(node, DictConfig) else node
