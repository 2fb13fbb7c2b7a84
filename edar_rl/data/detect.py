"""Which external dataset format a folder holds, and the ``edar-rl convert`` command it needs.

Recognised by what the folders hold (the table of :mod:`edar_rl.data.convert`, which converts
them): ``meta/info.json`` (LeRobot), ``ep_start_end_ids.npy`` (a CALVIN split, or a dataset root
with a ``training`` split), ``*.hdf5`` files (LIBERO). Nothing here imports a reader, so the
dataset format itself (:mod:`edar_rl.data.format`) can name the command for a folder it refuses.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

__all__ = ["DatasetFormat", "FORMATS", "detect_format", "convert_hint", "resolve_source"]

DatasetFormat = Literal["lerobot", "calvin", "libero"]
FORMATS: tuple[str, ...] = ("lerobot", "calvin", "libero")


def resolve_source(path: str | Path) -> Path:
    """The folder or file a converter reads: a CALVIN dataset root becomes its ``training`` split."""
    path = Path(path)
    if path.is_dir() and not (path / "ep_start_end_ids.npy").exists() and (path / "training" / "ep_start_end_ids.npy").exists():
        return path / "training"
    return path


def detect_format(path: str | Path) -> DatasetFormat | None:
    """Which external format ``path`` holds, or ``None`` (an edar_rl dataset, or nothing known).

    Args:
        path: a dataset folder (or a LIBERO ``.hdf5`` file).
    """
    path = resolve_source(path)
    if path.is_file():
        return "libero" if path.suffix == ".hdf5" else None
    if not path.is_dir() or (path / "meta.json").exists():
        return None
    if (path / "meta" / "info.json").exists():
        return "lerobot"
    if (path / "ep_start_end_ids.npy").exists():
        return "calvin"
    if next(path.glob("*.hdf5"), None) is not None:
        return "libero"
    return None


def convert_hint(path: str | Path) -> str | None:
    """The ``edar-rl convert`` command for ``path`` when it holds a known external format, else ``None``."""
    fmt = detect_format(path)
    if fmt is None:
        return None
    name = Path(path).name or "dataset"
    return f"it is a {fmt} dataset: convert it first with `edar-rl convert src={path} out_dir=data/{name}`"
