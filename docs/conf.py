"""Sphinx configuration of the edar_rl docs (``./run.sh docs`` builds them offline into docs/_build/html)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
# The tutorials run while the docs build: headless rendering, no hub look-ups, one thread per process.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

project = "edar_rl"
author = "edar_rl contributors"
copyright = "2026, edar_rl contributors"
release = "0.1.0"

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
    "myst_parser",
    "sphinx_gallery.gen_gallery",
    "sphinx_copybutton",
]

source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
exclude_patterns = ["_build", "tutorials/README.rst", "generated/tutorials/*.ipynb", "generated/tutorials/*.py",
                    "generated/tutorials/*.zip", "generated/tutorials/*.json"]
myst_enable_extensions = ["colon_fence", "dollarmath"]
myst_heading_anchors = 3

# API reference: every public package documents what its __all__ exports. Simulators that are not
# installed in the docs environment (LIBERO, CALVIN) are mocked so their modules still import.
autodoc_default_options = {"members": True, "undoc-members": False, "show-inheritance": True}
autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_typehints_format = "short"
autodoc_mock_imports = ["libero", "calvin_env", "robosuite", "pybullet", "calvin_agent"]
autoclass_content = "both"
# Methods without a docstring of their own are not listed with their base class's (gymnasium's, TorchRL's).
autodoc_inherit_docstrings = False
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_rtype = False
# Attributes: sections as fields: a property documented by autodoc is not described twice.
napoleon_use_ivar = True
nitpicky = False
# A class re-exported by a package (edar_rl.data.NormalizationStats is edar_rl.normalization's) is documented on
# both pages, so a type hint naming it has two targets; either is right.
suppress_warnings = ["ref.python"]
# Nothing is fetched while building (the machines reach package registries only): no intersphinx.

sphinx_gallery_conf = {
    "examples_dirs": "tutorials",
    "gallery_dirs": "generated/tutorials",
    "filename_pattern": r"/tutorial_",
    "abort_on_example_error": True,
    "download_all_examples": False,
    "write_computation_times": False,
    "remove_config_comments": True,
    "within_subsection_order": "FileNameSortKey",
    "show_memory": False,
    "capture_repr": ("_repr_html_", "__repr__"),
}

html_theme = "furo"
html_title = "edar_rl"
html_static_path = ["_static"]
html_theme_options = {"navigation_with_keys": True}
html_show_sourcelink = False
