"""A multirun's jobs all come from one snapshot of the config tree.

Hydra composes each job of a multirun from the files on disk when that job starts, so an edit
to ``conf/`` during a sweep would change its later jobs. :class:`SweepSnapshot` (a Hydra
callback, ``conf/hydra/default.yaml``) copies every folder of the config search path (cmde's
``conf/`` and any ``--config-dir``) into ``<sweep dir>/configs/`` when the multirun starts and
composes every job from that copy. A sweep resumed into the same folder
(``hydra.sweep.dir=<sweep> ckpt_path=last``) composes from the copy it took then, and says so
when the live tree has changed since. Launchers that compose every job up front (submitit,
joblib) compose them from the copy too.

Every run (single or multirun) then records, in its ``.hydra/`` folder, its resolved config
(``resolved.yaml``) and the hash of the config tree it came from (``config_tree.json``), which
``cmde-report`` compares across the jobs of one folder.

The copy replaces the file sources of Hydra's config repository
(``GlobalHydra.instance().config_loader().repository.sources``, internal to Hydra 1.3: pinned by
``tests/test_faults.py``).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import sys
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from cmde import files
from cmde.core.errors import ConfigError

SNAPSHOT = "configs"  # in the sweep folder: one sub-folder per search-path folder, and MANIFEST
MANIFEST = "snapshot.json"
RESOLVED = "resolved.yaml"  # in a run's .hydra/
TREE = "config_tree.json"  # in a run's .hydra/
CONFIG_SUFFIXES = (".yaml", ".yml")  # what Hydra reads from a config folder


def _config_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*") if p.suffix in CONFIG_SUFFIXES and p.is_file())


def tree_hash(folders: list[Path]) -> str:
    """The SHA-256 of the config files under ``folders`` (in order): each file's path relative
    to its folder and its bytes, so a copy hashes as its original."""
    sha = hashlib.sha256()
    for index, folder in enumerate(folders):
        for path in _config_files(folder):
            sha.update(f"{index}/{path.relative_to(folder).as_posix()}\0".encode())
            sha.update(path.read_bytes() + b"\0")
    return sha.hexdigest()


def _file_folder(scheme: str, path: str) -> Path | None:
    """The folder of a ``file://`` config source, None for any other kind (``pkg://``) or a
    folder that does not exist."""
    return Path(path) if scheme == "file" and Path(path).is_dir() else None


def _copy(folders: list[Path], snapshot: Path) -> None:
    """The config files of ``folders`` into ``snapshot/<index>/``, with a manifest; a folder
    that appears complete or not at all (copied aside, then renamed)."""
    tmp = snapshot.with_name(f".{snapshot.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    for index, folder in enumerate(folders):
        for path in _config_files(folder):
            target = tmp / str(index) / path.relative_to(folder)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(path, target)
        (tmp / str(index)).mkdir(parents=True, exist_ok=True)
    stamp = datetime.now(timezone.utc).isoformat(timespec="seconds")
    manifest = {"hash": tree_hash(folders), "sources": [str(f) for f in folders], "taken": stamp}
    files.write_json(tmp / MANIFEST, manifest)
    try:
        os.rename(tmp, snapshot)
    except OSError:  # another process of this sweep took it first: use that one
        shutil.rmtree(tmp, ignore_errors=True)
        if not (snapshot / MANIFEST).is_file():
            raise


def use_snapshot(sweep_dir: Path) -> Path:
    """Compose every later config of this process from ``<sweep_dir>/configs/`` (taken now
    unless the folder holds one already) and return that folder."""
    from hydra._internal.core_plugins.file_config_source import FileConfigSource
    from hydra.core.global_hydra import GlobalHydra

    repository = GlobalHydra.instance().config_loader().repository
    slots = [(i, _file_folder(s.scheme(), s.path)) for i, s in enumerate(repository.sources)]
    slots = [(i, folder) for i, folder in slots if folder is not None]
    folders = [folder for _, folder in slots]
    snapshot = sweep_dir / SNAPSHOT
    if not (snapshot / MANIFEST).is_file():
        sweep_dir.mkdir(parents=True, exist_ok=True)
        _copy(folders, snapshot)
    else:
        taken = files.read_json(snapshot / MANIFEST)
        if len(taken.get("sources", [])) != len(folders):
            raise ConfigError(
                f"'{snapshot}': this sweep was started with {len(taken.get('sources', []))} config folder(s), "
                f"now {len(folders)} (give the same --config-dir options to resume it)"
            )
        if taken["hash"] != tree_hash(folders):
            print(
                f"note: the configs changed since this sweep started ({taken['taken']}); its jobs compose "
                f"from the snapshot taken then, {snapshot}",
                file=sys.stderr,
            )
    for index, (slot, _) in enumerate(slots):
        source = repository.sources[slot]
        repository.sources[slot] = FileConfigSource(source.provider, f"file://{snapshot / str(index)}")
    return snapshot


class SweepSnapshot(Callback):
    """Hydra callback: a multirun composes all its jobs from one snapshot (module docstring)."""

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        use_snapshot(Path(config.hydra.sweep.dir))


def record(cfg: DictConfig) -> None:
    """Write the run's resolved config and its config tree's hash into its ``.hydra/`` folder
    (nothing where Hydra keeps no such folder, ``hydra.output_subdir=null``; a config that does
    not resolve is left to the command to report)."""
    from hydra.core.hydra_config import HydraConfig

    if not HydraConfig.initialized() or HydraConfig.get().output_subdir is None:
        return
    hydra = HydraConfig.get()
    folder = Path(hydra.runtime.output_dir) / hydra.output_subdir
    sources = [_file_folder(s.schema, s.path) for s in hydra.runtime.config_sources]
    sources = [s for s in sources if s is not None]
    try:
        resolved = OmegaConf.to_yaml(cfg, resolve=True)
    except OmegaConfBaseException:
        return
    files.write_text(folder / RESOLVED, resolved)
    files.write_json(folder / TREE, {"hash": tree_hash(sources), "sources": [str(s) for s in sources]})
