"""The install ships `edar_rl` alone: the recipes and their configs under `edar_rl.recipes`, no top-level `recipes`."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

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


def test_torch_range_and_the_api_its_lower_end_must_have():
    """``torch>=2.11,<2.14`` (GPU machines keep the CUDA build they carry); the torch API the code uses exists.

    Every attribute below is one edar_rl calls outside torch's long-stable core; each was found in the sources
    of the torch 2.11.0 wheel (its Python files, inspected 2026-12-22: the AOTInductor package loader with
    ``load_constants(..., user_managed=)`` / ``get_call_spec`` / ``boxed_run``, FSDP2's public ``fully_shard``,
    the inductor options of ``edar_rl.compilation``, the CPU-capability probes, the fused optimisers' CPU and
    CUDA support). The range's upper end is the newest torch tested (the CPU pin of ``run.sh``).
    """
    import importlib

    import torch

    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    (spec,) = [d for d in deps if d.startswith("torch") and not d.startswith("torchrl")]
    assert spec == "torch>=2.11,<2.14", spec
    version = tuple(int(x) for x in torch.__version__.split("+")[0].split(".")[:2])
    assert (2, 11) <= version < (2, 14), torch.__version__
    # the CPU pin stays on the pip line that installs the project, in each of run.sh's environments
    installs = [line for line in (ROOT / "run.sh").read_text().splitlines() if "pip install" in line and " -e " in line]
    assert len(installs) == 3 and all(re.search(r'pip install -q (--[\w-]+ )*"torch==2\.13\.0" -e ', line)
                                      for line in installs), installs
    for module, names in {
        "torch._inductor": ["aoti_compile_and_package", "aoti_load_package"],
        "torch.export": ["export"],
        "torch.utils._pytree": ["treespec_loads"],
        "torch.distributed.fsdp": ["fully_shard"],
        "torch.distributed.checkpoint.state_dict": ["StateDictOptions", "get_model_state_dict",
                                                    "set_model_state_dict", "get_optimizer_state_dict"],
        "torch.utils.flop_counter": ["FlopCounterMode"],
        "torch": ["set_float32_matmul_precision", "get_default_device", "compile"],
        "torch.cuda": ["is_bf16_supported", "get_rng_state", "set_rng_state"],
    }.items():
        mod = importlib.import_module(module)
        assert all(hasattr(mod, n) for n in names), (module, [n for n in names if not hasattr(mod, n)])
    from torch._inductor import config

    for option in ("cpp_wrapper", "freezing", "max_autotune", "max_autotune_gemm_backends",
                   "autotune_num_choices_displayed", "max_autotune_report_choices_stats"):
        assert hasattr(config, option), option
    from torch.utils._foreach_utils import _get_fused_kernels_supported_devices

    assert {"cpu", "cuda"} <= set(_get_fused_kernels_supported_devices())


def test_test_commands_get_one_worker_per_core_under_their_own_omp_setting():
    """run.sh sets OMP_NUM_THREADS=1 before it counts the cores for pytest-xdist, and GNU nproc answers that
    variable: counted plainly, every test run got one worker and left the other cores idle."""
    cores = int(subprocess.run(["env", "-u", "OMP_NUM_THREADS", "-u", "OMP_THREAD_LIMIT", "nproc"],
                               capture_output=True, text=True, check=True).stdout)
    if cores < 2:
        pytest.skip("one core: one worker either way")
    text = (ROOT / "run.sh").read_text()
    start = text.index("test_workers() {")
    function = text[start:text.index("\n}\n", start) + 3]
    out = subprocess.run(["bash", "-c", function + "test_workers"], capture_output=True, text=True, check=True,
                         env={**os.environ, "OMP_NUM_THREADS": "1", "EDAR_TEST_WORKERS": ""}).stdout
    assert int(out) == min(cores, 4)
