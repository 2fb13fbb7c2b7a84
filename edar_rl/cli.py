"""``edar-rl``: one command whose subcommands run the recipes.

Usage::

    edar-rl demo                                   # the whole pipeline on an embedded default
    edar-rl collect tasks=MT10 episodes_per_task=20 out_dir=data/mt10
    edar-rl collect benchmark=libero "suites=[libero_object]" episodes_per_task=20 out_dir=data/libero_object
    edar-rl convert src=<LeRobot folder | CALVIN split | LIBERO *.hdf5 folder> out_dir=data/name
    edar-rl train-edar data.dir=data/mt10 out_dir=runs/edar
    edar-rl train-policy data.dir=data/mt10 edar_dir=runs/edar/edar out_dir=runs/policy
    edar-rl evaluate agent_dir=runs/policy/agent tasks=MT10
    edar-rl finetune agent_dir=runs/policy/agent data.dir=data/mt10 out_dir=runs/finetune [method=awr]
    edar-rl summary data/mt10                      # what a dataset holds
    edar-rl <command> --config <name>_toy ...      # the toy config of any recipe
    edar-rl <command> --cfg                        # print the composed config and exit

Arguments after the command are Hydra overrides of the recipe's config
(``recipes/config/<command>.yaml``, installed as ``edar_rl/recipes/config``). They are checked
before any work starts (:mod:`edar_rl.config_validation`): an unknown key is refused, with or
without ``+``, and the closest keys are suggested; numbers out of range are named by their key.

Expected mistakes (:class:`edar_rl.errors.UserError`: a bad config, a missing or damaged file, an
unknown name) print one line, ``edar-rl <command>: error: <what is wrong> — <what to do>``, and
exit with status 2; ``--debug`` (or ``HYDRA_FULL_ERROR=1``) shows their traceback. Any other
exception keeps its traceback. A failed run removes the ``out_dir`` it created itself unless it
holds something a rerun resumes from (a training state, finished episodes); it never touches an
``out_dir`` that existed before.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import shutil
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from edar_rl.errors import ConfigError, UserError, format_user_error

__all__ = ["main", "compose_config", "config_dir", "recipe_main", "COMMANDS"]

#: command -> (recipe module in :mod:`edar_rl.recipes`, default config name)
COMMANDS: dict[str, tuple[str, str]] = {
    "collect": ("collect", "collect"),
    "convert": ("convert", "convert"),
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
    elif module == "convert":
        from edar_rl.recipes.convert import main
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


def compose_config(config_name: str, overrides: list[str] | None = None, *, command: str | None = None):
    """Compose ``recipes/config/<config_name>.yaml`` with Hydra overrides (no working-dir change).

    Every override is checked first (:func:`edar_rl.config_validation.check_overrides`): an
    unknown key is refused even with ``+``.

    Raises:
        ConfigError: an unknown config name, override key or group option, or any other
            composition error of Hydra's.
    """
    from hydra import compose, initialize_config_dir
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    from edar_rl.config_validation import check_overrides

    root = config_dir()
    if not (root / f"{config_name}.yaml").is_file():
        names = sorted(p.stem for p in root.glob("*.yaml"))
        raise ConfigError(f"no config named {config_name!r}", hint=f"pass --config with one of {names}")

    def _compose(ovs: list[str]):
        try:
            with initialize_config_dir(config_dir=str(root), version_base=None):
                return compose(config_name=config_name, overrides=ovs)
        except (HydraException, OmegaConfBaseException) as err:
            lines = [ln.strip() for ln in str(err).splitlines() if ln.strip()]
            raise ConfigError(lines[0] if lines else type(err).__name__,
                              hint=" ".join(lines[1:]) or "check the overrides") from err

    return _compose(check_overrides(root, list(overrides or []), _compose, command=command))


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


#: Sub-folders of an ``out_dir`` that only log a run: a failed run that wrote nothing else left nothing to resume.
_LOG_DIRS = ("metrics", "tensorboard")


def _resumable(out_dir: Path) -> bool:
    return any(p.is_file() and p.relative_to(out_dir).parts[0] not in _LOG_DIRS for p in out_dir.rglob("*"))


@contextlib.contextmanager
def _no_half_made_output(out_dir: str | None) -> Iterator[None]:
    """On failure, remove ``out_dir`` if this run created it and nothing in it can be resumed."""
    path = Path(out_dir) if out_dir else None
    existed = path is None or path.exists()
    try:
        yield
    except BaseException:
        if not existed and path.exists():
            if _resumable(path):
                logging.getLogger(__name__).warning(
                    "%s keeps what this run finished: rerun the same command to resume, or delete it.", path)
            else:
                shutil.rmtree(path, ignore_errors=True)
        raise


def _debug_requested(args: argparse.Namespace) -> bool:
    return bool(args.debug) or os.environ.get("HYDRA_FULL_ERROR") == "1"


def main(argv: list[str] | None = None) -> int:
    """Run ``edar-rl <command> [overrides]``; returns the exit status (2 for an expected mistake)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog="edar-rl", description=__doc__.split("\n\n")[0])
    parser.add_argument("command", choices=sorted([*COMMANDS, "summary"]))
    parser.add_argument("--config", default=None, help="config name in recipes/config (default: the command's)")
    parser.add_argument("--cfg", action="store_true", help="print the composed config and exit")
    parser.add_argument("--debug", action="store_true",
                        help="show the traceback of expected errors too (as HYDRA_FULL_ERROR=1 does)")
    parser.add_argument("overrides", nargs="*", help="Hydra overrides, e.g. optim.steps=100")
    args = parser.parse_intermixed_args(argv)
    try:
        return _run(args)
    except UserError as err:
        if _debug_requested(args):
            raise
        sys.stderr.write(format_user_error(args.command, err) + "\n")
        return 2


def _run(args: argparse.Namespace) -> int:
    from edar_rl.threads import configure_threads, passive_openmp_defaults

    _headless_defaults()
    passive_openmp_defaults()  # before torch loads its OpenMP runtime (the recipes import it)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")

    if args.command == "summary":
        from edar_rl.data.summary import main as summary_main

        return int(summary_main(args.overrides) or 0)

    from edar_rl.config_validation import check_config, context_from_dataset

    cfg = compose_config(args.config or COMMANDS[args.command][1], args.overrides, command=args.command)
    check_config(cfg, command=args.command)
    if args.cfg:
        from omegaconf import OmegaConf

        sys.stdout.write(OmegaConf.to_yaml(cfg))
        return 0
    context_from_dataset(cfg, explicit={o.split("=", 1)[0].lstrip("+~") for o in args.overrides})
    configure_threads(processes=_computing_processes(args.command, cfg))
    with _no_half_made_output(cfg.get("out_dir")):
        recipe_main(args.command)(cfg)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
