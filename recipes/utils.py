"""``make_*`` factories shared by the recipes: configs in, library objects and keyword arguments out.

Library classes and functions take typed keyword arguments; this is the only place that reads
Hydra configs (STYLE.md §9).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from edar_rl.compilation import TrainingCompile
from edar_rl.context import ContextSpec
from edar_rl.errors import ConfigError
from edar_rl.modules import EDAR, EDARConfig

__all__ = [
    "to_container",
    "make_context_spec",
    "make_edar",
    "make_instruction_config",
    "logger_kwargs",
    "training_options",
    "read_json",
    "write_json",
]


def to_container(cfg: DictConfig | dict) -> dict[str, Any]:
    return OmegaConf.to_container(cfg, resolve=True) if isinstance(cfg, DictConfig) else dict(cfg)


def make_context_spec(cfg: DictConfig, data_dir: str | Path | None = None) -> ContextSpec:
    """The ``context`` config as a :class:`ContextSpec`; with ``data_dir``, the state segments of its
    benchmark (CALVIN's 39-d state is cut into other entities than Meta-World's)."""
    return ContextSpec.from_config(to_container(cfg), data_dir)


def make_edar(model_cfg: DictConfig, *, action_dim: int, chunk_size: int, context_tokens: tuple[int, int]) -> EDAR:
    m = to_container(model_cfg)
    cfg = EDARConfig.from_preset(
        m.get("preset", "cpu_small"),
        variant=m.get("variant", "edar"),
        action_dim=action_dim,
        chunk_size=chunk_size,
        context_dim=context_tokens[1],
        num_context_tokens=context_tokens[0],
        latent_dim=m.get("latent_dim"),
        num_latent_tokens=int(m.get("num_latent_tokens", 4)),
        decoder_mask=m.get("decoder_mask", "appendix_a"),
    )
    return EDAR(cfg)


def make_instruction_config(policy_cfg: DictConfig) -> dict[str, Any]:
    return dict(to_container(policy_cfg).get("instruction") or {"kind": "hashed", "dim": 64})


def logger_kwargs(logger_cfg: DictConfig) -> dict[str, Any]:
    """The ``logger`` config group as :class:`edar_rl.trainer.Trainer` keyword arguments."""
    return {
        "log_every": int(logger_cfg.log_every),
        "checkpoint_every": int(logger_cfg.checkpoint_every),
        "tensorboard": bool(logger_cfg.tensorboard),
        "progress": bool(logger_cfg.progress),
    }


def training_options(optim_cfg: DictConfig, *, key: str = "optim") -> dict[str, Any]:
    """An ``optim`` section's ``precision`` / ``compile`` as the training functions' keyword arguments.

    ``precision``: ``fp32``, ``bf16`` or ``auto`` (bf16 on CUDA); ``compile``: ``false``, ``true`` or ``auto``
    (compile on CUDA). Both ``auto`` in the ``+paper=...`` recipes, which are GPU recipes.

    Raises:
        ConfigError: a ``compile`` value that is none of the three (the precision is checked with the config).
    """
    compile: TrainingCompile = optim_cfg.get("compile", False)
    if not (isinstance(compile, bool) or compile == "auto"):
        raise ConfigError(f"{key}.compile={compile!r} is not a compile option", key=f"{key}.compile",
                          hint="write false, true (torch.compile the step) or auto (compile on CUDA only)")
    return {"precision": str(optim_cfg.get("precision", "fp32")), "compile": compile}


def ema_decay(optim_cfg: DictConfig, *, key: str = "policy_optim") -> float | None:
    """An ``optim`` section's ``ema_decay`` (``null``: no weight average) as a float, checked.

    Raises:
        ConfigError: a value that is not a number in ``(0, 1)``.
    """
    value = optim_cfg.get("ema_decay")
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 < float(value) < 1.0:
        raise ConfigError(f"{key}.ema_decay={value!r} is not a decay", key=f"{key}.ema_decay",
                          hint="write a number in (0, 1), e.g. 0.9999 (Diffusion Policy's), or null for no average")
    return float(value)


def write_json(path: str | Path, obj: Any) -> None:
    from edar_rl.checkpoint import atomic_write_json

    atomic_write_json(path, obj)


def read_json(path: str | Path) -> Any:
    return json.loads(Path(path).read_text())
