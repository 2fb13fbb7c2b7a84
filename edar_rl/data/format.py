"""The on-disk dataset format every edar_rl data source writes and every trainer reads.

A dataset is a directory::

    my_dataset/
        meta.json          # DatasetMeta: tasks + instructions, views, image size, fps, episode
                           # boundaries, collection config, normalisation stats, dropped episodes
        frames/            # a TensorDict memory map (written through TorchRL's LazyMemmapStorage)
            meta.json      #   tensordict's own layout file
            action.memmap ...

``frames`` holds one row per frame, episodes stored contiguously in episode order:

===================  =====================  ===============================================
key                  dtype / shape          meaning
===================  =====================  ===============================================
``IMAGE_KEY``        uint8 ``[T,M,3,H,W]``  the ``M`` camera views (optional)
``STATE_KEY``        float32 ``[T,S]``      proprioception
``SIM_STATE_KEY``    float32 ``[T,S_sim]``  full simulator state (optional)
``ACTION_KEY``       float32 ``[T,A]``      the raw action taken at this frame
``SUCCESS_KEY``      bool ``[T,1]``         task solved at this frame
``EPISODE_KEY``      int64 ``[T]``          episode index (0 ... E-1)
``TASK_KEY``         int64 ``[T]``          task index into ``meta.tasks``
``STEP_KEY``         int64 ``[T]``          step inside the episode
===================  =====================  ===============================================

Frame ``t`` pairs the observation *before* action ``t`` with that action (the LeRobot and
CALVIN convention); the observation after an episode's last action is not stored. Instructions
are strings in ``meta.json`` (one per task, optionally one per episode), frames carry the task
id: no string storage in the memory map.

Everything is written into a temporary sibling directory and moved into place with
:func:`os.replace`, so an interrupted write never leaves a half dataset under the final name.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import uuid
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyMemmapStorage

from edar_rl.checkpoint import atomic_write_json
from edar_rl.data.detect import convert_hint
from edar_rl.errors import UserFileExistsError, UserFileNotFoundError, UserValueError, missing_key_error
from edar_rl.normalization import NormalizationMode, NormalizationStats
from edar_rl.keys import (
    ACTION_KEY,
    EPISODE_KEY,
    IMAGE_KEY,
    SIM_STATE_KEY,
    STATE_KEY,
    STEP_KEY,
    SUCCESS_KEY,
    TASK_KEY,
)

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "DatasetMeta",
    "EpisodeInfo",
    "DatasetWriter",
    "EdarDataset",
    "load_dataset",
    "merge_datasets",
]

logger = logging.getLogger(__name__)

FORMAT_NAME = "edar_rl.dataset"
FORMAT_VERSION = 1
_REQUIRED_FRAME_KEYS = (ACTION_KEY, STATE_KEY)
_OPTIONAL_FRAME_KEYS = (IMAGE_KEY, SIM_STATE_KEY, SUCCESS_KEY)


@dataclass
class EpisodeInfo:
    """One episode's entry in ``meta.json``: frames ``start ... start + length - 1``."""

    index: int
    task_id: int
    start: int
    length: int
    success: bool
    instruction: str | None = None


@dataclass
class DatasetMeta:
    """The JSON side of a dataset (``meta.json``).

    Args:
        tasks: task names, indexed by ``TASK_KEY``.
        instructions: one natural-language instruction per task (same order as ``tasks``).
        views: camera names, in the order of ``IMAGE_KEY``'s view dimension (empty: no images).
        image_size: ``[H, W]`` of the stored images, ``None`` without images.
        fps: control frequency, when known.
        episodes: episode boundaries (see :class:`EpisodeInfo`).
        num_frames: total number of frames.
        action_dim / state_dim / sim_state_dim: feature sizes (``sim_state_dim`` 0 when absent).
        normalization: :meth:`NormalizationStats.to_dict` of the frames.
        source: where the data came from (``"metaworld"``, ``"lerobot"``, ``"calvin"``, ...).
        collection: the configuration that produced the data.
        view_mapping: ``{source view: view}`` a conversion named the views with (``{"image":
            "agentview", "image2": "robot0_eye_in_hand"}`` for the HuggingFace LIBERO dataset;
            :mod:`edar_rl.envs.cameras`); empty when the views keep their source's names.
        benchmark: the simulator whose cameras ``views`` are (``"libero"``, ``"calvin"``...), when
            known; ``None`` leaves it to ``source`` (:func:`~edar_rl.envs.cameras.dataset_benchmark`).
        dropped_episodes: episodes discarded while collecting/converting (e.g. failed demos).
        dropped_per_task: the same count per task name.
    """

    tasks: list[str]
    instructions: list[str]
    views: list[str]
    image_size: list[int] | None
    fps: float | None
    episodes: list[EpisodeInfo]
    num_frames: int
    action_dim: int
    state_dim: int
    sim_state_dim: int
    normalization: dict[str, Any]
    source: str = "unknown"
    collection: dict[str, Any] = field(default_factory=dict)
    dropped_episodes: int = 0
    dropped_per_task: dict[str, int] = field(default_factory=dict)
    view_mapping: dict[str, str] = field(default_factory=dict)
    benchmark: str | None = None
    format: str = FORMAT_NAME
    version: int = FORMAT_VERSION

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> DatasetMeta:
        if d.get("format") != FORMAT_NAME:
            raise UserValueError(
                f"Not an edar_rl dataset: meta.json has format={d.get('format')!r}, expected {FORMAT_NAME!r}",
                hint="convert it first (edar-rl collect, or a reader in edar_rl.data)",
            )
        if int(d.get("version", -1)) > FORMAT_VERSION:
            raise UserValueError(
                f"Dataset format version {d['version']} is newer than this edar_rl ({FORMAT_VERSION})",
                hint="upgrade edar_rl",
            )
        d = dict(d)
        d["episodes"] = [EpisodeInfo(**e) for e in d["episodes"]]
        return cls(**d)

    @property
    def stats(self) -> NormalizationStats:
        return NormalizationStats.from_dict(self.normalization)

    def instruction_of_episode(self, episode: int) -> str:
        ep = self.episodes[episode]
        return ep.instruction if ep.instruction is not None else self.instructions[ep.task_id]


def _replace_dir(tmp: Path, final: Path, overwrite: bool) -> None:
    if final.exists():
        if not overwrite:
            shutil.rmtree(tmp, ignore_errors=True)
            raise UserFileExistsError(f"{final} already exists", hint="pass overwrite=true or choose another out_dir")
        trash = final.with_name(f".{final.name}.old-{uuid.uuid4().hex[:8]}")
        os.replace(final, trash)
        os.replace(tmp, final)
        shutil.rmtree(trash, ignore_errors=True)
    else:
        os.replace(tmp, final)


class DatasetWriter:
    """Write a dataset episode by episode, memory-flat, atomically.

    Episodes are spilled to per-episode memory maps in a temporary directory next to
    ``out_dir``; :meth:`close` copies them into one TorchRL ``LazyMemmapStorage`` of the exact
    size, computes the normalisation statistics, writes ``meta.json`` and moves the directory
    into place. Until then nothing exists under ``out_dir``.

    Args:
        out_dir: the dataset directory to create.
        overwrite: replace an existing ``out_dir`` (atomically) instead of raising.

    Examples:
        >>> w = DatasetWriter(tmp_path / "ds")  # doctest: +SKIP
        >>> w.add_episode(frames, task_id=0, success=True)  # frames: TensorDict [L]
        >>> w.close(tasks=["reach"], instructions=["reach the goal"], views=[], fps=80)
    """

    def __init__(self, out_dir: str | Path, *, overwrite: bool = False) -> None:
        self.out_dir = Path(out_dir)
        if self.out_dir.exists() and not overwrite:
            raise UserFileExistsError(f"{self.out_dir} already exists",
                                      hint="pass overwrite=true or choose another out_dir")
        self.overwrite = overwrite
        self.out_dir.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.out_dir.with_name(f".{self.out_dir.name}.tmp-{uuid.uuid4().hex[:8]}")
        (self._tmp / "staging").mkdir(parents=True)
        self._episodes: list[EpisodeInfo] = []
        self._keys: list = []
        self._num_frames = 0
        self._closed = False

    @property
    def num_episodes(self) -> int:
        return len(self._episodes)

    def add_episode(
        self,
        frames: TensorDictBase,
        *,
        task_id: int,
        success: bool,
        instruction: str | None = None,
    ) -> int:
        """Append one episode ``frames`` (batch size ``[L]``); returns its episode index.

        ``frames`` must hold ``ACTION_KEY`` and ``STATE_KEY`` and may hold ``IMAGE_KEY``,
        ``SIM_STATE_KEY`` and ``SUCCESS_KEY``; every episode must carry the same keys.
        """
        if self._closed:
            raise RuntimeError("DatasetWriter is closed.")
        if frames.batch_dims != 1 or frames.shape[0] == 0:
            raise ValueError(f"An episode is a TensorDict with batch size [L], L > 0; got {tuple(frames.shape)}.")
        present = set(frames.keys(include_nested=True, leaves_only=True))
        missing = [k for k in _REQUIRED_FRAME_KEYS if k not in present]
        if missing:
            raise missing_key_error(f"Episode frames miss {missing}", present)
        keys = [k for k in (*_REQUIRED_FRAME_KEYS, *_OPTIONAL_FRAME_KEYS) if k in present]
        if not self._episodes:
            self._keys = keys
        elif keys != self._keys:
            raise ValueError(f"Episode {len(self._episodes)} has keys {keys}, earlier episodes had {self._keys}.")
        length = frames.shape[0]
        index = len(self._episodes)
        td = TensorDict(batch_size=[length])
        for key in keys:
            value = frames.get(key)
            if key == IMAGE_KEY:
                value = value.to(torch.uint8)
            elif key == SUCCESS_KEY:
                value = value.to(torch.bool).reshape(length, 1)
            else:
                value = value.to(torch.float32)
            td.set(key, value)
        td.set(EPISODE_KEY, torch.full((length,), index, dtype=torch.int64))
        td.set(TASK_KEY, torch.full((length,), int(task_id), dtype=torch.int64))
        td.set(STEP_KEY, torch.arange(length, dtype=torch.int64))
        td.memmap(self._tmp / "staging" / f"{index:08d}", copy_existing=True)
        self._episodes.append(
            EpisodeInfo(
                index=index,
                task_id=int(task_id),
                start=self._num_frames,
                length=length,
                success=bool(success),
                instruction=instruction,
            )
        )
        self._num_frames += length
        return index

    def close(
        self,
        *,
        tasks: Sequence[str],
        instructions: Sequence[str],
        views: Sequence[str] = (),
        fps: float | None = None,
        source: str = "unknown",
        collection: Mapping[str, Any] | None = None,
        dropped_episodes: int = 0,
        dropped_per_task: Mapping[str, int] | None = None,
        normalization_mode: NormalizationMode = "mean_std",
        view_mapping: Mapping[str, str] | None = None,
        benchmark: str | None = None,
    ) -> Path:
        """Finish the dataset and move it to ``out_dir``; returns ``out_dir`` (the fields: :class:`DatasetMeta`)."""
        if self._closed:
            raise RuntimeError("DatasetWriter is closed.")
        if not self._episodes:
            shutil.rmtree(self._tmp, ignore_errors=True)
            raise ValueError(f"No episode was added to {self.out_dir}: nothing to write.")
        if len(tasks) != len(instructions):
            raise ValueError(f"{len(tasks)} tasks but {len(instructions)} instructions: give one per task.")
        bad = sorted({e.task_id for e in self._episodes if not 0 <= e.task_id < len(tasks)})
        if bad:
            raise ValueError(f"Episodes use task ids {bad} outside the {len(tasks)} tasks given.")
        storage = LazyMemmapStorage(self._num_frames, scratch_dir=self._tmp / "frames")
        staged = sorted((self._tmp / "staging").iterdir())
        for ep, path in zip(self._episodes, staged):
            storage.set(torch.arange(ep.start, ep.start + ep.length), TensorDict.load_memmap(path))
        del storage
        shutil.rmtree(self._tmp / "staging")
        frames = TensorDict.load_memmap(self._tmp / "frames")
        has_sim = SIM_STATE_KEY in self._keys
        stats = NormalizationStats.from_data(
            action=frames.get(ACTION_KEY),
            state=frames.get(STATE_KEY),
            sim_state=frames.get(SIM_STATE_KEY) if has_sim else None,
            mode=normalization_mode,
        )
        has_img = IMAGE_KEY in self._keys
        if has_img:
            n_views = frames.get(IMAGE_KEY).shape[1]
            if len(views) != n_views:
                shutil.rmtree(self._tmp, ignore_errors=True)
                raise ValueError(f"The images have {n_views} views but {len(views)} view names were given: {list(views)}.")
        meta = DatasetMeta(
            tasks=list(tasks),
            instructions=list(instructions),
            views=list(views) if has_img else [],
            image_size=list(frames.get(IMAGE_KEY).shape[-2:]) if has_img else None,
            fps=float(fps) if fps is not None else None,
            episodes=self._episodes,
            num_frames=self._num_frames,
            action_dim=int(frames.get(ACTION_KEY).shape[-1]),
            state_dim=int(frames.get(STATE_KEY).shape[-1]),
            sim_state_dim=int(frames.get(SIM_STATE_KEY).shape[-1]) if has_sim else 0,
            normalization=stats.to_dict(),
            source=source,
            collection=dict(collection or {}),
            dropped_episodes=int(dropped_episodes),
            dropped_per_task=dict(dropped_per_task or {}),
            view_mapping=dict(view_mapping or {}),
            benchmark=benchmark,
        )
        del frames
        atomic_write_json(self._tmp / "meta.json", meta.to_dict())
        _replace_dir(self._tmp, self.out_dir, self.overwrite)
        self._closed = True
        logger.info(
            "Wrote %s: %d episodes, %d frames (%d dropped).",
            self.out_dir,
            len(self._episodes),
            self._num_frames,
            dropped_episodes,
        )
        return self.out_dir

    def abort(self) -> None:
        """Discard everything written so far."""
        shutil.rmtree(self._tmp, ignore_errors=True)
        self._closed = True


def _check_memmap_sizes(frames_dir: Path) -> None:
    """Refuse memory-mapped columns whose file is shorter than its recorded shape (a truncated copy).

    Checked *before* loading: opening a short memmap file read-write silently grows it with
    zeros, and reading past its end kills the process with SIGBUS.
    """
    for meta_path in sorted(frames_dir.rglob("meta.json")):
        try:
            entries = json.loads(meta_path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise UserValueError(f"{meta_path} is corrupted ({err})",
                                 hint="re-collect or re-convert the dataset") from err
        for name, info in entries.items():
            if not isinstance(info, dict) or "shape" not in info or "dtype" not in info:
                continue
            file = meta_path.parent / f"{name}.memmap"
            dtype = getattr(torch, str(info["dtype"]).removeprefix("torch."), None)
            if dtype is None or not file.exists():
                continue
            expected = int(torch.Size(info["shape"]).numel()) * torch.empty((), dtype=dtype).element_size()
            actual = file.stat().st_size
            if actual < expected:
                raise UserValueError(
                    f"The frames of {frames_dir.parent} are truncated or corrupted: {file} holds {actual} bytes, "
                    f"its shape {info['shape']} needs {expected} (an interrupted copy leaves such files)",
                    hint="re-collect or re-convert the dataset",
                )


class EdarDataset:
    """A dataset directory opened for reading: memory-mapped frames + :class:`DatasetMeta`.

    Args:
        path: the dataset directory.

    Attributes:
        frames: the memory-mapped TensorDict of all frames (batch size ``[T]``).
        meta: the :class:`DatasetMeta`.
        stats: the :class:`NormalizationStats` stored with the dataset.

    Examples:
        >>> ds = EdarDataset("data/mt10_demos")  # doctest: +SKIP
        >>> ds.frames[ACTION_KEY].shape, ds.meta.tasks[:2]
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        meta_path = self.path / "meta.json"
        if not meta_path.exists():
            hint = ""
            if self.path.exists():
                hint = f" (found: {sorted(p.name for p in self.path.iterdir())[:10]})"
            raise UserFileNotFoundError(
                f"{meta_path} not found{hint}: {self.path} is not an edar_rl dataset",
                # a LeRobot / CALVIN / LIBERO folder gets the command that converts it
                hint=convert_hint(self.path) or "pass the folder written by `edar-rl collect` (or by a reader in "
                "edar_rl.data, or `edar-rl convert`)",
            )
        try:
            with open(meta_path) as f:
                self.meta = DatasetMeta.from_dict(json.load(f))
        except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError) as err:
            raise UserValueError(
                f"{meta_path} is corrupted or not an edar_rl dataset description ({type(err).__name__}: {err})",
                hint="re-collect or re-convert the dataset",
            ) from err
        _check_memmap_sizes(self.path / "frames")
        try:
            self.frames: TensorDictBase = TensorDict.load_memmap(self.path / "frames")
        except (OSError, ValueError, RuntimeError) as err:
            # numpy refuses a memmap file shorter than its recorded shape: a truncated copy.
            raise UserValueError(
                f"The frames of {self.path} are truncated or corrupted ({type(err).__name__}: {err}; a copy "
                "interrupted mid-way leaves such files)",
                hint="re-collect or re-convert the dataset",
            ) from err
        if self.frames.shape[0] != self.meta.num_frames:
            raise UserValueError(
                f"{self.path}: frames hold {self.frames.shape[0]} rows but meta.json says {self.meta.num_frames}",
                hint="re-collect or re-convert the dataset",
            )
        self.stats = self.meta.stats

    def __len__(self) -> int:
        return self.meta.num_frames

    @property
    def num_episodes(self) -> int:
        return len(self.meta.episodes)

    def episode(self, index: int) -> TensorDictBase:
        """The frames of episode ``index`` (a memory-mapped view)."""
        ep = self.meta.episodes[index]
        return self.frames[ep.start : ep.start + ep.length]

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}({str(self.path)!r}, episodes={self.num_episodes}, "
            f"frames={len(self)}, tasks={len(self.meta.tasks)}, views={self.meta.views})"
        )


def load_dataset(path: str | Path) -> EdarDataset:
    """Open the dataset directory ``path`` (see :class:`EdarDataset`)."""
    return EdarDataset(path)


def merge_datasets(
    parts: Sequence[str | Path],
    out_dir: str | Path,
    *,
    overwrite: bool = False,
    source: str | None = None,
    collection: Mapping[str, Any] | None = None,
    normalization_mode: NormalizationMode = "mean_std",
) -> Path:
    """Concatenate datasets (e.g. per-task shards) into one; tasks are united by name.

    Views, image size and feature sizes must agree. Dropped-episode counts add up; the first part's
    ``view_mapping`` and ``benchmark`` are the merged dataset's.
    """
    if not parts:
        raise ValueError("merge_datasets needs at least one dataset.")
    datasets = [EdarDataset(p) for p in parts]
    first = datasets[0].meta
    tasks: list[str] = []
    instructions: list[str] = []
    for ds in datasets:
        m = ds.meta
        for name, attr in (("views", "views"), ("image size", "image_size"), ("action dim", "action_dim")):
            if getattr(m, attr) != getattr(first, attr):
                raise ValueError(
                    f"Cannot merge {ds.path} with {datasets[0].path}: {name} {getattr(m, attr)} != {getattr(first, attr)}."
                )
        for t, ins in zip(m.tasks, m.instructions):
            if t not in tasks:
                tasks.append(t)
                instructions.append(ins)
    writer = DatasetWriter(out_dir, overwrite=overwrite)
    dropped = 0
    dropped_per_task: dict[str, int] = {}
    try:
        for ds in datasets:
            m = ds.meta
            remap = {i: tasks.index(t) for i, t in enumerate(m.tasks)}
            for ep in m.episodes:
                frames = ds.episode(ep.index)
                writer.add_episode(
                    frames, task_id=remap[ep.task_id], success=ep.success, instruction=ep.instruction
                )
            dropped += m.dropped_episodes
            for t, n in m.dropped_per_task.items():
                dropped_per_task[t] = dropped_per_task.get(t, 0) + n
        return writer.close(
            tasks=tasks,
            instructions=instructions,
            views=first.views,
            fps=first.fps,
            source=source or first.source,
            collection=collection if collection is not None else first.collection,
            dropped_episodes=dropped,
            dropped_per_task=dropped_per_task,
            normalization_mode=normalization_mode,
            view_mapping=first.view_mapping,
            benchmark=first.benchmark,
        )
    except BaseException:
        writer.abort()
        raise
