"""``edar-rl``: one command whose subcommands run the recipes.

Usage::

    edar-rl demo                                   # the whole pipeline on an embedded default
    edar-rl collect tasks=MT10 episodes_per_task=20 out_dir=data/mt10
    edar-rl train-edar data.dir=data/mt10 out_dir=runs/edar
    edar-rl train-policy data.dir=data/mt10 edar_dir=runs/edar/edar out_dir=runs/policy
    edar-rl evaluate agent_dir=runs/policy/agent tasks=MT10
    edar-rl finetune agent_dir=runs/policy/agent data.dir=data/mt10 out_dir=runs/finetune [method=awr]
    edar-rl summary data/mt10                      # what a dataset holds
    edar-rl <command> --config <name>_toy ...      # the toy config of any recipe
    edar-rl <command> --cfg                        # print the composed config and exit

Arguments after the command are Hydra overrides of the recipe's config
(``recipes/config/<command>.yaml``, installed as ``edar_rl/recipes/config``).
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = ["main", "compose_config", "config_dir", "recipe_main", "COMMANDS"]

#: command -> (recipe module in :mod:`edar_rl.recipes`, default config name)
COMMANDS: dict[str, tuple[str, str]] = {
    "collect": ("collect", "collect"),
    "train-edar": ("train_edar", "train_edar"),
    "train-policy": ("train_policy", "train_policy"),
    "evaluate": ("evaluate", "evaluate"),
    "demo": ("demo", "demo"),
    "finetune": ("finetune", "finetune"),
}


def config_dir() -> Path:
    """The recipes' Hydra config folder (``recipes/config`` in the checkout)."""
    from edar_rl import recipes

    return Path(recipes.__file__).resolve().parent / "config"


def recipe_main(command: str) -> Callable[[Any], Any]:
    """The ``main(cfg)`` of ``command``'s recipe (imported on demand: each pulls in torch and its stack)."""
    module = COMMANDS[command][0]
    if module == "collect":
        from edar_rl.recipes.collect import main
    elif module == "train_edar":
        from edar_rl.recipes.train_edar import main
    elif module == "train_policy":
        from edar_rl.recipes.train_policy import main
    elif module == "evaluate":
        from edar_rl.recipes.evaluate import main
    elif module == "demo":
        from edar_rl.recipes.demo import main
    else:
        from edar_rl.recipes.finetune import main
    return main


def compose_config(config_name: str, overrides: list[str] | None = None):
    """Compose ``recipes/config/<config_name>.yaml`` with Hydra overrides (no working-dir change)."""
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(config_dir()), version_base=None):
        return compose(config_name=config_name, overrides=list(overrides or []))


def _headless_defaults() -> None:
    # MuJoCo picks its OpenGL backend when first imported (also in worker processes, which inherit
    # the environment): without a display only EGL works, so default to it before anything loads.
    if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
        os.environ.setdefault("MUJOCO_GL", "egl")
        os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])


def _computing_processes(command: str, cfg: Any) -> int:
    # Processes of this command that compute at once: its workers (collect / evaluate; each pins one
    # thread, the main process waits), else the torchrun ranks on this node (1 without torchrun).
    if command in ("collect", "evaluate"):
        return max(1, int(cfg.get("num_workers", 1) or 1))
    return max(1, int(os.environ.get("LOCAL_WORLD_SIZE", "1")))


def main(argv: list[str] | None = None) -> int:
    from edar_rl.threads import configure_threads, passive_openmp_defaults

    _headless_defaults()
    passive_openmp_defaults()  # before torch loads its OpenMP runtime (the recipes import it)
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog="edar-rl", description=__doc__.split("\n\n")[0])
    parser.add_argument("command", choices=sorted([*COMMANDS, "summary"]))
    parser.add_argument("--config", default=None, help="config name in recipes/config (default: the command's)")
    parser.add_argument("--cfg", action="store_true", help="print the composed config and exit")
    parser.add_argument("overrides", nargs="*", help="Hydra overrides, e.g. optim.steps=100")
    args = parser.parse_intermixed_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")

    if args.command == "summary":
        from edar_rl.data.summary import main as summary_main

        return int(summary_main(args.overrides) or 0)

    cfg = compose_config(args.config or COMMANDS[args.command][1], args.overrides)
    if args.cfg:
        from omegaconf import OmegaConf

        sys.stdout.write(OmegaConf.to_yaml(cfg))
        return 0
    configure_threads(processes=_computing_processes(args.command, cfg))
    recipe_main(args.command)(cfg)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
