"""Resumable training state: model, optimiser, scheduler, step and RNG, without pickles.

A training run that is killed resumes from its last state and continues
*identically* to an uninterrupted run: the state holds every source of
randomness the loop uses (torch's global generator, the current CUDA device's
generator when CUDA is in use, and the named generators passed in, e.g. the
data sampler's). Tensors are saved from wherever they live and load onto the
model's device: a state written on a GPU resumes on a CPU-only machine and the
reverse (only bit-identity across devices is lost). Tensors go to safetensors; the optimiser's
param groups, the scheduler state and the step go to JSON.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from edar_rl.checkpoint import CheckpointError, atomic_write_json

__all__ = ["save_training_state", "load_training_state", "saved_step", "TRAINING_STATE_DIR"]

logger = logging.getLogger(__name__)

TRAINING_STATE_DIR = "training_state"
_TENSORS = "state.safetensors"
_JSON = "state.json"
_AVERAGED = "ema"


def _flatten_optimizer(optim: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    sd = optim.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for idx, slots in sd["state"].items():
        for name, value in slots.items():
            if torch.is_tensor(value):
                tensors[f"optim/{idx}/{name}"] = value.detach().cpu().contiguous()
            else:
                scalars.setdefault(str(idx), {})[name] = value
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def _unflatten_optimizer(tensors: dict[str, torch.Tensor], info: dict[str, Any]) -> dict[str, Any]:
    state: dict[int, dict[str, Any]] = {}
    for key, value in tensors.items():
        if key.startswith("optim/"):
            _, idx, name = key.split("/", 2)
            state.setdefault(int(idx), {})[name] = value
    for idx, slots in info.get("scalars", {}).items():
        state.setdefault(int(idx), {}).update(slots)
    return {"state": state, "param_groups": info["param_groups"]}


def save_training_state(
    path: str | os.PathLike,
    *,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler | None,
    step: int,
    generators: dict[str, torch.Generator] | None = None,
    extra: dict[str, Any] | None = None,
    averaged: torch.nn.Module | None = None,
) -> Path:
    """Write the full training state into directory ``path`` (atomically, JSON last).

    ``averaged``: the run's weight average (:func:`edar_rl.ema.make_ema`), saved beside the model.
    """
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    tensors = {f"model/{k}": v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    if averaged is not None:
        tensors.update({f"{_AVERAGED}/{k}": v.detach().cpu().contiguous() for k, v in averaged.state_dict().items()})
    optim_tensors, optim_info = _flatten_optimizer(optimizer)
    tensors.update(optim_tensors)
    tensors["rng/torch"] = torch.get_rng_state()
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        # the noise of a GPU step (flow times, Z_0) comes from the current device's generator
        tensors["rng/cuda"] = torch.cuda.get_rng_state()
    for name, gen in (generators or {}).items():
        tensors[f"rng/{name}"] = gen.get_state()
    tmp = path / f".{_TENSORS}.tmp"
    save_file(tensors, str(tmp))
    os.replace(tmp, path / _TENSORS)
    atomic_write_json(
        path / _JSON,
        {
            "step": int(step),
            "optimizer": optim_info,
            "scheduler": scheduler.state_dict() if scheduler is not None else None,
            "generators": sorted(generators or {}),
            "extra": extra or {},
            # the average's cap (edar_rl.ema): the same weights averaged under another cap are another run
            "ema_decay": getattr(averaged, "max_decay", None),
        },
    )
    return path


def saved_step(path: str | os.PathLike) -> int | None:
    """The step a state written by :func:`save_training_state` holds, read without loading its tensors (for
    progress reports on a run that is still writing it); ``None`` when ``path`` holds no state yet."""
    info = Path(path) / _JSON
    return int(json.loads(info.read_text()).get("step", 0)) if info.exists() else None


def load_training_state(
    path: str | os.PathLike,
    *,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler | None,
    generators: dict[str, torch.Generator] | None = None,
    averaged: torch.nn.Module | None = None,
) -> dict[str, Any]:
    """Restore a state written by :func:`save_training_state` in place; returns ``{"step", "extra"}``.

    ``averaged``: the run's weight average, restored when the state holds one.

    Raises:
        CheckpointError: the state is incomplete, corrupted, or from a different model, or it was
            saved with a weight average and the run has none (or the reverse, or another ``ema_decay``).
    """
    path = Path(path)
    if not (path / _JSON).exists() or not (path / _TENSORS).exists():
        raise CheckpointError(f"No complete training state in {path} (need {_JSON} and {_TENSORS}).")
    try:
        info = json.loads((path / _JSON).read_text())
        tensors = load_file(str(path / _TENSORS))
    except Exception as err:  # noqa: BLE001 - any decoding failure means a damaged file
        raise CheckpointError(f"Training state in {path} is corrupted ({err}); delete it to restart.") from err
    model_sd = {k[len("model/") :]: v for k, v in tensors.items() if k.startswith("model/")}
    expected = model.state_dict()
    if set(model_sd) != set(expected) or any(model_sd[k].shape != v.shape for k, v in expected.items()):
        raise CheckpointError(
            f"Training state in {path} was saved from a different model configuration; "
            f"use a fresh output directory or the original config."
        )
    averaged_sd = {k[len(_AVERAGED) + 1 :]: v for k, v in tensors.items() if k.startswith(f"{_AVERAGED}/")}
    if bool(averaged_sd) != (averaged is not None):  # checked before anything is loaded
        saved, now = ("with", "without") if averaged_sd else ("without", "with")
        raise CheckpointError(
            f"Training state in {path} was saved {saved} a weight average (ema_decay) and this run is {now} one; "
            f"resume with the run's own ema_decay, or use a fresh output directory."
        )
    saved_decay, decay = info.get("ema_decay"), getattr(averaged, "max_decay", None)
    if saved_decay is not None and decay is not None and float(saved_decay) != float(decay):
        raise CheckpointError(
            f"Training state in {path} was saved with ema_decay={saved_decay} and this run asks for {decay}; "
            f"resume with ema_decay={saved_decay}, or use a fresh output directory."
        )
    model.load_state_dict(model_sd)
    if averaged is not None:
        averaged.load_state_dict(averaged_sd)
    optimizer.load_state_dict(_unflatten_optimizer(tensors, info["optimizer"]))
    if scheduler is not None and info.get("scheduler") is not None:
        scheduler.load_state_dict(info["scheduler"])
    torch.set_rng_state(tensors["rng/torch"])
    if "rng/cuda" in tensors:
        if torch.cuda.is_available():
            torch.cuda.set_rng_state(tensors["rng/cuda"])
        else:
            logger.info("Training state in %s was saved on a GPU: resuming on the CPU (its CUDA generator is unused).",
                        path)
    for name, gen in (generators or {}).items():
        if f"rng/{name}" not in tensors:
            raise CheckpointError(f"Training state in {path} has no state for generator {name!r}.")
        gen.set_state(tensors[f"rng/{name}"])
    return {"step": int(info["step"]), "extra": info.get("extra", {})}
