"""The install ships `edar_rl` alone: the recipes and their configs under `edar_rl.recipes`, no top-level `recipes`."""

from __future__ import annotations

import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _setuptools_config() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]


def test_every_subpackage_is_listed():
    listed = set(_setuptools_config()["packages"])
    on_disk = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "edar_rl").rglob("__init__.py")}
    assert on_disk | {"edar_rl.recipes"} == listed, "pyproject.toml [tool.setuptools] packages is out of date"
    assert _setuptools_config()["package-dir"] == {"edar_rl.recipes": "recipes"}


def test_wheel_has_no_top_level_recipes(tmp_path):
    src = tmp_path / "src"
    for name in ("edar_rl", "recipes"):
        shutil.copytree(ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", str(src),
                    "-w", str(tmp_path / "wheel")], check=True, capture_output=True, cwd=tmp_path)
    (wheel,) = (tmp_path / "wheel").glob("*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")} == {"edar_rl"}
    assert "edar_rl/recipes/train_edar.py" in names and "edar_rl/recipes/config/train_edar_toy.yaml" in names
    assert "edar_rl/recipes/config/paper/metaworld.yaml" in names


def test_simulator_extras_carry_what_their_features_import():
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]

    def names(extra):
        return {req.split(";")[0].split("[")[0].split("=")[0].split("<")[0].split(">")[0].strip() for req in extras[extra]}

    # evaluation videos (video_episodes, CALVIN's chains) write through imageio in every simulator's venv
    for extra in ("metaworld", "libero", "calvin"):
        assert "imageio" in names(extra) or (extra == "metaworld" and "metaworld" in names(extra)), extra
    assert "h5py" in names("libero")  # LIBERO's original HDF5 demonstrations
