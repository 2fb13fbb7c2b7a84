"""Convert an external dataset (LeRobot v2.1/v3.0 folder, CALVIN split, LIBERO HDF5 files) into our format.

Command::

    edar-rl convert src=datasets/libero_10_lerobot out_dir=data/libero_10
    edar-rl convert src=task_D_D out_dir=data/calvin_D image_size=64           # the training split
    edar-rl convert src=datasets/libero_spatial out_dir=data/libero_spatial    # *_demo.hdf5 files
    edar-rl convert src=datasets/libero out_dir=data/libero image_size=128 \
        "views={image: agentview, image2: robot0_eye_in_hand}"                 # LeRobot views -> LIBERO cameras

The format is detected (``format=auto``; see :mod:`edar_rl.data.convert`); options left ``null``
take the converter's defaults, and an option that does not apply to the detected format is
refused. The output is what ``edar-rl train-edar data.dir=...`` reads. ``views`` names the
converted views after the simulator's cameras, the names an evaluation renders (the mapping shown
above is the default for LeRobot's LIBERO datasets: :mod:`edar_rl.envs.cameras`); it is stored in
the dataset's ``meta.json`` (``view_mapping``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from edar_rl.data.convert import convert_dataset, detect_format
from edar_rl.errors import ConfigError

from .utils import to_container

#: config keys passed to the converter as keyword arguments (``null``: its default)
_OPTIONS = ("image_size", "max_episodes", "camera_keys", "segments", "views", "benchmark", "action", "realign")


def main(cfg: DictConfig) -> dict[str, Any]:
    c = to_container(cfg)
    if not c.get("src"):
        raise ConfigError("src is not set", hint="pass src=<LeRobot folder | CALVIN split | LIBERO *.hdf5 folder>",
                          key="src")
    src = Path(c["src"])
    out_dir = c.get("out_dir") or str(Path("data") / (src.stem if src.is_file() else src.name))
    fmt = c.get("format", "auto")
    options = {k: c.get(k) for k in _OPTIONS}
    views = options.get("views")
    if views is not None and not isinstance(views, (list, dict)):
        raise ConfigError(f"views={views!r} is neither a list nor a mapping", key="views",
                          hint="pass views={image: agentview, image2: robot0_eye_in_hand} (source view: camera) "
                               "or views=[agentview_rgb] (the views to read)")
    if isinstance(views, list):
        options["views"] = tuple(views)
    out = convert_dataset(src, out_dir, format=fmt, overwrite=bool(c.get("overwrite", False)), **options)
    return {"dataset_dir": str(out), "format": detect_format(src) if fmt == "auto" else fmt}
