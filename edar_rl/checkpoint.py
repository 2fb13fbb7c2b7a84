"""Checkpoints as ``model.safetensors`` + ``config.json``, written atomically, checked on load.

Nothing here unpickles: weights are safetensors, everything else is JSON. The
JSON records the kind of model, its config, free metadata (normalisation
statistics, encoder identity, ...), the edar_rl version, the git revision and
the SHA-256 of the weights file, so a truncated or swapped weights file is
refused instead of silently loading.

Atomicity: each file is written under a temporary name in the target directory
and moved into place with :func:`os.replace`; ``config.json`` is written last, so
a directory without it (a kill mid-write) is reported as incomplete.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from edar_rl.errors import UserError

__all__ = [
    "CheckpointError",
    "Checkpoint",
    "save_checkpoint",
    "load_checkpoint",
    "atomic_write_bytes",
    "atomic_write_json",
    "git_revision",
    "WEIGHTS_NAME",
    "CONFIG_NAME",
]

logger = logging.getLogger(__name__)

WEIGHTS_NAME = "model.safetensors"
CONFIG_NAME = "config.json"
FORMAT_VERSION = 1


class CheckpointError(UserError, RuntimeError):
    """A checkpoint is missing, damaged, or does not match what it is loaded into.

    A :class:`~edar_rl.errors.UserError`: ``edar-rl`` reports it in one line (exit status 2).
    """


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same directory and ``os.replace``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    """JSON counterpart of :func:`atomic_write_bytes` (indented, sorted keys)."""
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())


def git_revision() -> str:
    """The git commit of the edar_rl source tree, or ``"unknown"`` outside a checkout."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        )
        return out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@dataclass
class Checkpoint:
    """A loaded checkpoint: tensors plus the JSON fields."""

    path: Path
    kind: str
    config: dict[str, Any]
    metadata: dict[str, Any]
    state_dict: dict[str, torch.Tensor]
    info: dict[str, Any]

    def load_into(self, module: torch.nn.Module) -> None:
        """``load_state_dict`` with a readable refusal when names or shapes differ."""
        expected = module.state_dict()
        missing = sorted(set(expected) - set(self.state_dict))
        unexpected = sorted(set(self.state_dict) - set(expected))
        mismatched = [
            f"{k}: checkpoint {tuple(self.state_dict[k].shape)} vs model {tuple(v.shape)}"
            for k, v in expected.items()
            if k in self.state_dict and tuple(self.state_dict[k].shape) != tuple(v.shape)
        ]
        if missing or unexpected or mismatched:
            parts = []
            if missing:
                parts.append(f"missing tensors {missing[:5]}{'...' if len(missing) > 5 else ''}")
            if unexpected:
                parts.append(f"unexpected tensors {unexpected[:5]}{'...' if len(unexpected) > 5 else ''}")
            if mismatched:
                parts.append(f"shape mismatches {mismatched[:5]}{'...' if len(mismatched) > 5 else ''}")
            raise CheckpointError(
                f"Checkpoint {self.path} does not match the {type(module).__name__} built from its config: "
                + "; ".join(parts)
                + ". The weights were saved from a different model configuration; use the config.json that came "
                "with them, or retrain."
            )
        module.load_state_dict(self.state_dict, strict=True)


def save_checkpoint(
    path: str | os.PathLike,
    state_dict: dict[str, torch.Tensor],
    *,
    kind: str,
    config: dict[str, Any],
    metadata: dict[str, Any] | None = None,
) -> Path:
    """Save ``state_dict`` as safetensors and ``config``/``metadata`` as JSON in directory ``path``."""
    from edar_rl import __version__

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().contiguous().cpu() for k, v in state_dict.items()}
    fd, tmp = tempfile.mkstemp(dir=path, prefix=f".{WEIGHTS_NAME}.", suffix=".tmp")
    os.close(fd)
    try:
        save_file(tensors, tmp)
        digest = _sha256(Path(tmp))
        os.replace(tmp, path / WEIGHTS_NAME)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    info = {
        "format": "edar_rl",
        "format_version": FORMAT_VERSION,
        "kind": kind,
        "edar_rl_version": __version__,
        "git_revision": git_revision(),
        "weights_sha256": digest,
        "config": config,
        "metadata": metadata or {},
    }
    atomic_write_json(path / CONFIG_NAME, info)
    return path


def load_checkpoint(path: str | os.PathLike, *, kind: str, map_location: str | torch.device = "cpu") -> Checkpoint:
    """Read a checkpoint directory written by :func:`save_checkpoint` and verify it.

    Raises:
        CheckpointError: the directory or a file is missing, the JSON is invalid,
            the checkpoint is of another kind, or the weights are truncated/corrupted.
    """
    path = Path(path)
    if not path.is_dir():
        raise CheckpointError(f"No checkpoint directory at {path}",
                              hint=f"pass a folder with {CONFIG_NAME} and {WEIGHTS_NAME} (the output of a training run)")
    cfg_path, w_path = path / CONFIG_NAME, path / WEIGHTS_NAME
    if not cfg_path.exists():
        raise CheckpointError(
            f"{path} has no {CONFIG_NAME}: the checkpoint is incomplete (the save was interrupted?) or not an "
            f"edar_rl checkpoint. Files present: {sorted(p.name for p in path.iterdir())}."
        )
    try:
        info = json.loads(cfg_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CheckpointError(f"{cfg_path} is not valid JSON ({err}); the file is corrupted",
                              hint="copy the checkpoint again or retrain it") from err
    if not isinstance(info, dict) or info.get("format") != "edar_rl":
        raise CheckpointError(f"{cfg_path} is not an edar_rl checkpoint config (no 'format': 'edar_rl')",
                              hint="point to a folder written by edar-rl train-edar / train-policy")
    if info.get("kind") != kind:
        raise CheckpointError(
            f"{path} holds a {info.get('kind')!r} checkpoint, but a {kind!r} checkpoint was expected",
            hint=f"pass the folder of a {kind!r} checkpoint",
        )
    if not w_path.exists():
        raise CheckpointError(f"{path} has {CONFIG_NAME} but no {WEIGHTS_NAME}; copy the weights file next to it.")
    digest = _sha256(w_path)
    if info.get("weights_sha256") not in (None, digest):
        raise CheckpointError(
            f"{w_path} does not match the SHA-256 recorded in {CONFIG_NAME}: it is truncated, corrupted, or from "
            f"another checkpoint. Re-download or re-save it."
        )
    try:
        state_dict = load_file(w_path, device=str(map_location))
    except (SafetensorError, OSError, ValueError) as err:
        raise CheckpointError(f"{w_path} could not be read as safetensors ({err}); the file is corrupted",
                              hint="copy the checkpoint again or retrain it") from err
    return Checkpoint(
        path=path,
        kind=kind,
        config=info.get("config", {}),
        metadata=info.get("metadata", {}),
        state_dict=state_dict,
        info=info,
    )
