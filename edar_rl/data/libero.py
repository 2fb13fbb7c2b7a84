"""Read LIBERO's original HDF5 demonstrations into the edar_rl format.

LIBERO (https://github.com/Lifelong-Robot-Learning/LIBERO) distributes each task's 50 human
demonstrations as one ``<task>_demo.hdf5`` file (robomimic's layout), written by its
``scripts/create_dataset.py``::

    data/                              attrs: problem_info (JSON, with "language_instruction"),
                                              env_args, bddl_file_name, macros_image_convention
        demo_0/
            actions        [T, 7]      delta end-effector action (what the env takes)
            states         [T, D]      flattened MuJoCo state *before* action t
            robot_states   [T, 9]
            rewards, dones [T]
            obs/
                agentview_rgb     uint8 [T, 128, 128, 3]   third-person view, upside down
                eye_in_hand_rgb   uint8 [T, 128, 128, 3]   wrist view, upside down
                ee_pos [T, 3], ee_ori [T, 3] (axis-angle), ee_states [T, 6], gripper_states [T, 2],
                joint_states [T, 7]
        demo_1/ ...

Two properties of that script decide how the reader pairs things:

- **Images are upside down** (robosuite's OpenGL convention); they are rotated by 180 degrees
  here, exactly as :class:`~edar_rl.envs.libs.libero.LiberoEnv` rotates its renders, and the two
  views are named after the env's cameras (``agentview``, ``robot0_eye_in_hand``), so a policy
  trained on them meets the same pixels and view names in the env.
- **Observations are recorded after each action** (``obs, ... = env.step(action)``), while
  ``states[t]`` is the state *before* action ``t``. Our format pairs the observation before
  action ``t`` with that action, so by default (``realign=True``) frame ``t`` holds the
  observation recorded after action ``t - 1``, ``states[t]`` and ``actions[t]``: the first action
  of a demonstration is dropped (its observation before is not stored).

``STATE_KEY`` is the 8-d state of :class:`~edar_rl.envs.libs.libero.LiberoEnv` (end-effector
position, axis-angle, the two gripper joint positions: ``ee_states ++ gripper_states``) and
``SIM_STATE_KEY`` the flattened MuJoCo state (what the env's ``SIM_STATE_KEY`` holds). Each file
is one task: its name without ``_demo.hdf5``, its instruction from ``problem_info``.

``views`` reads other arrays, or names them otherwise: a sequence of ``obs/`` arrays (named by
:data:`LIBERO_HDF5_VIEWS`, others as they are) or a ``{array: camera}`` mapping, stored in
``meta.json`` as ``view_mapping``; the names are checked against LIBERO's cameras
(:func:`~edar_rl.envs.cameras.check_views`) before anything is read. A damaged file (not HDF5,
unreadable ``problem_info``, missing arrays, arrays of different lengths) is a one-line
:class:`~edar_rl.errors.UserError` naming it.

Install: ``h5py`` comes with the ``libero`` extra (``pip install "torch==2.13.0" -e ".[libero]"``).
"""

from __future__ import annotations

import importlib.util
import json
import logging
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from edar_rl.data.format import DatasetWriter
from edar_rl.envs.cameras import check_views, split_views
from edar_rl.errors import UserFileNotFoundError, UserValueError, damaged_file, missing_key_error
from edar_rl.keys import ACTION_KEY, IMAGE_KEY, SIM_STATE_KEY, STATE_KEY, SUCCESS_KEY

__all__ = ["LIBERO_HDF5_VIEWS", "LiberoHDF5Reader", "convert_libero_hdf5", "libero_hdf5_files"]

logger = logging.getLogger(__name__)

_has_h5py = importlib.util.find_spec("h5py") is not None
#: HDF5 image arrays -> the LiberoEnv camera each one is (the view names of the converted dataset).
LIBERO_HDF5_VIEWS: dict[str, str] = {"agentview_rgb": "agentview", "eye_in_hand_rgb": "robot0_eye_in_hand"}
#: LIBERO's control frequency (create_dataset.py: control_freq=20).
LIBERO_FPS = 20.0
_REWRITE = "the file is damaged: copy (or record) it again"


def libero_hdf5_files(path: str | Path | Sequence[str | Path]) -> list[Path]:
    """The ``*.hdf5`` files of ``path``: a file, a folder of them (e.g. a suite's), or a list.

    Raises:
        FileNotFoundError: nothing to read there.
    """
    items = [path] if isinstance(path, (str, Path)) else list(path)
    files: list[Path] = []
    for item in map(Path, items):
        if item.is_dir():
            files.extend(sorted(item.glob("*.hdf5")))
        elif item.is_file():
            files.append(item)
        else:
            raise UserFileNotFoundError(f"{item} does not exist", hint="pass a LIBERO *_demo.hdf5 file or a folder of them")
    if not files:
        raise UserFileNotFoundError(f"no *.hdf5 file in {[str(i) for i in items]}",
                                    hint="LIBERO's demonstrations are <task>_demo.hdf5 files")
    return files


def _task_name(path: Path) -> str:
    return path.stem.removesuffix("_demo")


def _demo_order(name: str) -> tuple[int, str]:
    # demo_2 before demo_10
    suffix = name.rpartition("_")[2]
    return (int(suffix), name) if suffix.isdigit() else (1 << 30, name)


class LiberoHDF5Reader:
    """Episode iterator over LIBERO ``*_demo.hdf5`` files (see the module docstring).

    Args:
        path: one file, a folder of them (a suite), or a list of files.

    Keyword Args:
        views: HDF5 image arrays to read, in order (keys of :data:`LIBERO_HDF5_VIEWS`, or other
            ``obs/`` arrays, named as they are), or ``{array: LIBERO camera}``. Defaults to both views.
        realign (bool): pair each action with the observation before it (see the module
            docstring). ``False`` keeps the file's pairing (observation after the action).
            Defaults to ``True``.
        flip (bool): rotate the images by 180 degrees to upright. Defaults to ``True``.

    Raises:
        ImportError: ``h5py`` is not installed.

    Examples:
        >>> reader = LiberoHDF5Reader("datasets/libero_spatial")  # doctest: +SKIP
        >>> for frames, task, instruction in reader.iter_episodes(): ...
    """

    def __init__(
        self,
        path: str | Path | Sequence[str | Path],
        *,
        views: Sequence[str] | Mapping[str, str] = tuple(LIBERO_HDF5_VIEWS),
        realign: bool = True,
        flip: bool = True,
    ) -> None:
        if not _has_h5py:
            raise ImportError(
                'Reading LIBERO HDF5 demonstrations needs h5py: pip install h5py (it comes with the libero extra: '
                'pip install "torch==2.13.0" -e ".[libero]").'
            )
        self.files = libero_hdf5_files(path)
        self.views, self._view_names = split_views(views, lambda v: LIBERO_HDF5_VIEWS.get(v, v))
        check_views("libero", self._view_names, where=str(path), mapping=self.view_mapping)
        self.realign, self.flip = bool(realign), bool(flip)
        self.tasks = [_task_name(f) for f in self.files]
        if len(set(self.tasks)) != len(self.tasks):
            raise UserValueError(f"two files name the same task: {sorted(self.tasks)}", hint="convert them separately")
        self.instructions = [self._instruction(f) for f in self.files]

    @property
    def view_names(self) -> list[str]:
        """The converted views' names: the env cameras (``agentview``, ``robot0_eye_in_hand``)."""
        return list(self._view_names)

    @property
    def view_mapping(self) -> dict[str, str]:
        """``{HDF5 array: view name}``, what ``meta.json`` stores."""
        return dict(zip(self.views, self._view_names))

    @staticmethod
    def _instruction(path: Path) -> str:
        import h5py

        with damaged_file(path, what="HDF5 file", hint=_REWRITE):
            with h5py.File(path, "r") as f:
                has_data = "data" in f
                info = f["data"].attrs.get("problem_info") if has_data else None
        if not has_data:
            raise UserValueError(f"{path} has no 'data' group: it is not a LIBERO / robomimic demonstration file",
                                 hint="pass LIBERO's <task>_demo.hdf5 files (scripts/create_dataset.py writes them)")
        if info is not None:
            with damaged_file(path, what="the problem_info attribute of", hint=_REWRITE):
                parsed = json.loads(info if isinstance(info, str) else bytes(info).decode())
            text = parsed.get("language_instruction") if isinstance(parsed, dict) else None
            if text:
                return str(text).strip()
        # older files: the task name is the instruction with underscores (LIBERO's own fallback)
        return _task_name(path).split("SCENE", 1)[-1].lstrip("0123456789_").replace("_", " ")

    def _read_demo(self, demo, where: str) -> TensorDict:
        obs = demo.get("obs")
        present = sorted(demo.keys()) + [f"obs/{k}" for k in (obs.keys() if obs is not None else [])]
        need = ["actions", "states", *[f"obs/{v}" for v in self.views]]
        missing = [k for k in need if k not in present]
        if obs is not None and "ee_states" not in obs and not {"ee_pos", "ee_ori"} <= set(obs.keys()):
            missing.append("obs/ee_states (or obs/ee_pos + obs/ee_ori)")
        if obs is not None and "gripper_states" not in obs:
            missing.append("obs/gripper_states")
        if missing:
            raise missing_key_error(f"{where} misses {missing}", present, noun="Arrays", user=True,
                                    hint="LIBERO demonstrations come from scripts/create_dataset.py --use-camera-obs")
        with damaged_file(where, what="demonstration", hint=_REWRITE):
            ee = obs["ee_states"][()] if "ee_states" in obs else np.concatenate([obs["ee_pos"][()], obs["ee_ori"][()]], -1)
            state = np.concatenate([ee, obs["gripper_states"][()]], -1)
            images = [obs[v][()] for v in self.views]  # (T, H, W, 3) each
            actions, sim = demo["actions"][()], demo["states"][()]
        lengths = {"actions": len(actions), "states": len(sim), "obs/ee_states": len(state),
                   **{f"obs/{v}": len(img) for v, img in zip(self.views, images)}}
        if len(set(lengths.values())) > 1:
            raise UserValueError(f"{where} holds arrays of different lengths {lengths}", hint=_REWRITE)
        bad = [f"obs/{v} {tuple(img.shape)}" for v, img in zip(self.views, images) if img.ndim != 4 or img.shape[-1] != 3]
        if bad:
            raise UserValueError(f"{where}: {bad} are not [T, H, W, 3] RGB images", hint=_REWRITE)
        if self.realign:
            # obs[t] is recorded after action t: the observation before action t is obs[t - 1]
            state, images = state[:-1], [img[:-1] for img in images]
            actions, sim = actions[1:], sim[1:]
        if self.flip:
            images = [img[:, ::-1, ::-1] for img in images]  # LiberoEnv's upright rotation
        length = actions.shape[0]
        if length == 0:
            raise UserValueError(f"{where} has too few steps to pair observations with actions",
                                 hint="drop the demonstration, or convert with realign=false")
        views = torch.stack([torch.from_numpy(np.ascontiguousarray(img)).permute(0, 3, 1, 2) for img in images], 1)
        frames = TensorDict(
            {
                ACTION_KEY: torch.as_tensor(actions, dtype=torch.float32),
                STATE_KEY: torch.as_tensor(state, dtype=torch.float32),
                SIM_STATE_KEY: torch.as_tensor(sim, dtype=torch.float32),
                IMAGE_KEY: views.to(torch.uint8),
            },
            batch_size=[length],
        )
        if "dones" in demo:
            dones = np.asarray(demo["dones"][()]).astype(bool).reshape(-1)
            frames.set(SUCCESS_KEY, torch.from_numpy(dones[1:] if self.realign else dones).reshape(length, 1))
        return frames

    def iter_episodes(self, max_episodes: int | None = None) -> Iterator[tuple[TensorDict, int, str]]:
        """Yield ``(frames, task_id, instruction)`` per demonstration, ``frames`` a TensorDict ``[L]``."""
        import h5py

        n = 0
        for task_id, path in enumerate(self.files):
            with h5py.File(path, "r") as f:
                for name in sorted(f["data"].keys(), key=_demo_order):
                    if max_episodes is not None and n >= max_episodes:
                        return
                    demo = f["data"][name]
                    if not isinstance(demo, h5py.Group):
                        raise UserValueError(f"{path}:data/{name} is not a demonstration group", hint=_REWRITE)
                    yield self._read_demo(demo, f"{path}:data/{name}"), task_id, self.instructions[task_id]
                    n += 1


def convert_libero_hdf5(
    path: str | Path | Sequence[str | Path],
    out_dir: str | Path,
    *,
    views: Sequence[str] | Mapping[str, str] = tuple(LIBERO_HDF5_VIEWS),
    realign: bool = True,
    max_episodes: int | None = None,
    overwrite: bool = False,
) -> Path:
    """Convert LIBERO ``*_demo.hdf5`` files (one task each) into an edar_rl dataset directory.

    Args:
        path / views / realign: see :class:`LiberoHDF5Reader`.
        out_dir: the edar_rl dataset to write.
        max_episodes: convert only the first demonstrations (in file, then demo order).
        overwrite: replace an existing ``out_dir``.

    Returns:
        ``out_dir``.

    Examples:
        >>> convert_libero_hdf5("datasets/libero_spatial", "data/libero_spatial")  # doctest: +SKIP
    """
    reader = LiberoHDF5Reader(path, views=views, realign=realign)
    writer = DatasetWriter(out_dir, overwrite=overwrite)
    try:
        for frames, task_id, _ in reader.iter_episodes(max_episodes):
            # create_dataset.py replays successful human demonstrations only
            writer.add_episode(frames, task_id=task_id, success=True)
        return writer.close(
            tasks=reader.tasks,
            instructions=reader.instructions,
            views=reader.view_names,
            fps=LIBERO_FPS,
            source="libero",
            view_mapping=reader.view_mapping,
            benchmark="libero",
            collection={
                "files": [str(f) for f in reader.files],
                "views": list(reader.views),
                "realign": realign,
                "flip": True,
            },
        )
    except BaseException:
        writer.abort()
        raise
