"""The recipes behind ``edar-rl``: Hydra configs (``config/``) and one thin ``main(cfg)`` per command.

Installed as :mod:`edar_rl.recipes` (``pyproject.toml`` maps this folder there), so the
install claims no top-level ``recipes`` name. Each ``main`` turns its config into keyword
arguments of the library (:mod:`edar_rl.trainer`, :mod:`edar_rl.agent`, ...) and calls it.
"""
