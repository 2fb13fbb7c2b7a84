"""One entry point for every external dataset format: detect it, convert it (``edar-rl convert``).

Formats, recognised by what their folders hold:

===============  =====================================================  =====================================
``format``       recognised by                                          converter
===============  =====================================================  =====================================
``"lerobot"``    ``meta/info.json`` (LeRobot v2.1 / v3.0)               :func:`~edar_rl.data.lerobot.convert_lerobot`
``"calvin"``     ``ep_start_end_ids.npy`` (a split: ``training``, ...)  :func:`~edar_rl.data.calvin.convert_calvin`
``"libero"``     ``*.hdf5`` files (LIBERO's ``<task>_demo.hdf5``)       :func:`~edar_rl.data.libero.convert_libero_hdf5`
===============  =====================================================  =====================================

A CALVIN dataset root (``task_D_D``) is accepted too: its ``training`` split is converted.
"""

from __future__ import annotations

import inspect
from pathlib import Path
from typing import Any, Literal

from edar_rl.data.detect import FORMATS, DatasetFormat, convert_hint, detect_format, resolve_source
from edar_rl.errors import UserFileNotFoundError, UserValueError

# the detection lives in edar_rl.data.detect (the dataset format names the command without importing the
# readers); re-exported here, the one entry point
__all__ = ["DatasetFormat", "detect_format", "convert_dataset", "convert_hint", "resolve_source"]

def _converter(fmt: str):
    if fmt == "lerobot":
        from edar_rl.data.lerobot import convert_lerobot

        return convert_lerobot
    if fmt == "calvin":
        from edar_rl.data.calvin import convert_calvin

        return convert_calvin
    from edar_rl.data.libero import convert_libero_hdf5

    return convert_libero_hdf5


def convert_dataset(
    src: str | Path,
    out_dir: str | Path,
    *,
    format: DatasetFormat | Literal["auto"] = "auto",
    **options: Any,
) -> Path:
    """Convert ``src`` (LeRobot folder, CALVIN split, LIBERO HDF5 files) into an edar_rl dataset.

    Args:
        src: the external dataset (see the module docstring).
        out_dir: the edar_rl dataset to write.
        format: ``"auto"`` (detected) or one of ``"lerobot"``, ``"calvin"``, ``"libero"``.
        **options: the converter's keyword arguments (``image_size``, ``max_episodes``,
            ``overwrite``, ``camera_keys``, ``views``, ``segments``...); ``None`` values are dropped so a
            config can leave them unset. ``views`` names the converted views after the simulator's
            cameras (``{"image": "agentview", "image2": "robot0_eye_in_hand"}``; LeRobot's LIBERO
            names are mapped so by default): :mod:`edar_rl.envs.cameras`.

    Returns:
        ``out_dir``.

    Raises:
        UserFileNotFoundError: ``src`` does not exist.
        UserValueError: the format is unknown or cannot be detected, or an option does not belong
            to the detected converter (a ``ValueError``).
    """
    if not Path(src).exists():
        raise UserFileNotFoundError(f"src={src} does not exist",
                                    hint="pass a LeRobot folder, a CALVIN split or LIBERO *_demo.hdf5 files")
    source = resolve_source(src)
    fmt = detect_format(source) if format == "auto" else format
    if fmt is None:
        what = "an edar_rl dataset already" if (Path(src) / "meta.json").exists() else "no format we know"
        raise UserValueError(
            f"{src} is {what}",
            hint="edar-rl convert reads a LeRobot v2.1/v3.0 folder (meta/info.json), a CALVIN split "
            "(ep_start_end_ids.npy) or LIBERO *_demo.hdf5 files; pass format=lerobot|calvin|libero to force one",
        )
    if fmt not in FORMATS:
        raise UserValueError(f"Unknown dataset format {fmt!r}", hint=f"use one of {list(FORMATS)} or 'auto'")
    converter = _converter(fmt)
    options = {k: v for k, v in options.items() if v is not None}
    accepted = set(inspect.signature(converter).parameters) - {"root", "path", "out_dir"}
    unknown = sorted(set(options) - accepted)
    if unknown:
        raise UserValueError(f"Option(s) {unknown} do not apply to {fmt} data",
                             hint=f"leave them unset; the {fmt} converter's options: {sorted(accepted)}")
    return converter(source, out_dir, **options)
