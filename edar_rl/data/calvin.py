"""Read CALVIN's own dataset format into the edar_rl format.

CALVIN (https://github.com/mees/calvin) ships each split (e.g. ``task_ABC_D/training``) as::

    episode_0358482.npz ...          # one file per frame, named by its global frame id
        rgb_static   uint8 [200, 200, 3]   static camera
        rgb_gripper  uint8 [84, 84, 3]     gripper camera
        robot_obs    [15]   tcp pos (3), tcp euler (3), gripper width (1), joints (7), gripper action (1)
        scene_obs    [24]   sliding door, drawer, button, switch, lightbulb, green light, 3 blocks' poses
        actions      [7]    absolute tcp pos (3), euler (3), gripper (1)
        rel_actions  [7]    relative (normalised) tcp motion (6), gripper (1) -- what policies predict
    ep_start_end_ids.npy             # [N, 2] inclusive start / end frame ids of the play episodes
    lang_annotations/auto_lang_ann.npy  # {"info": {"indx": [(start, end), ...]},
                                        #  "language": {"ann": [str], "task": [str], "emb": ...}}

Two ways to cut it into episodes (``segments``):

- ``"language"`` (default): one episode per language annotation window (CALVIN's annotated
  ~64-frame task segments), task = the annotation's task name, instruction = its sentence (kept
  per episode in ``meta.json``; each task's instruction in ``meta.tasks`` is its first sentence);
- ``"episodes"``: the long unlabelled play episodes of ``ep_start_end_ids.npy``, one task
  ``"play"``.

Views are resized to one ``image_size`` (they differ natively: 200 and 84 px) with
:func:`edar_rl.envs.libs.calvin.resize_view`, the resize :class:`~edar_rl.envs.libs.calvin.CalvinEnv`
applies to its renders.
``STATE_KEY`` is ``robot_obs`` and ``SIM_STATE_KEY`` is ``robot_obs ++ scene_obs`` (39-d).
Views are named after CALVIN's cameras (``rgb_static`` -> ``static``), or by a ``views={array:
camera}`` mapping (stored in ``meta.json`` as ``view_mapping``), checked against
:data:`~edar_rl.envs.cameras.CALVIN_CAMERAS` before anything is read. A damaged file (an ``.npz``
or ``.npy`` that does not load, a frame missing an array or of another shape, annotations that do
not align) is a one-line :class:`~edar_rl.errors.UserError` naming it.

.. note:: **The one pickle we read.** ``auto_lang_ann.npy`` is an object array (a pickled dict),
    and it is the official distribution format, so it cannot be read with
    ``allow_pickle=False``. Instead of ``np.load(allow_pickle=True)`` we unpickle it with an
    unpickler that only resolves NumPy's array/scalar reconstructors and refuses every other
    global, so a tampered file cannot run code. Frame files are read with ``allow_pickle=False``.
"""

from __future__ import annotations

import logging
import pickle
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from tensordict import TensorDict

from edar_rl.data.format import DatasetWriter
from edar_rl.envs.cameras import check_views, split_views
from edar_rl.errors import UserFileNotFoundError, UserValueError, damaged_file, missing_key_error
from edar_rl.keys import ACTION_KEY, IMAGE_KEY, SIM_STATE_KEY, STATE_KEY

__all__ = ["CalvinReader", "convert_calvin", "load_calvin_language_annotations"]

logger = logging.getLogger(__name__)

CALVIN_FPS = 30.0
_RECOPY = "the CALVIN split is damaged: download (or unpack) it again"
_ALLOWED_GLOBALS = {
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
}


class _NumpyOnlyUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _ALLOWED_GLOBALS:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(
            f"Refusing to load global {module}.{name} from a CALVIN annotation file: only NumPy arrays, "
            "scalars and builtin containers are expected there."
        )


def _load_object_npy(path: Path) -> Any:
    with open(path, "rb") as f:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            _, _, dtype = np.lib.format.read_array_header_1_0(f)
        else:
            _, _, dtype = np.lib.format.read_array_header_2_0(f)
        if not dtype.hasobject:
            f.seek(0)
            return np.load(f, allow_pickle=False)
        arr = _NumpyOnlyUnpickler(f).load()
    return arr.item() if isinstance(arr, np.ndarray) and arr.shape == () else arr


def load_calvin_language_annotations(path: str | Path) -> dict[str, Any]:
    """Load ``auto_lang_ann.npy`` safely (see the module note).

    Returns:
        the annotation dict, ``{"info": {"indx": [(start, end), ...]}, "language": {"ann": [...],
        "task": [...], ...}}``.
    """
    path = Path(path)
    if not path.exists():
        raise UserFileNotFoundError(f"{path} not found (CALVIN's language annotations are in "
                                    "lang_annotations/auto_lang_ann.npy)", hint="convert with segments=episodes to use "
                                    "the unlabelled play episodes, or download the split again")
    with damaged_file(path, what="annotation file", hint=_RECOPY):
        ann = _load_object_npy(path)
    if not isinstance(ann, dict) or not isinstance(ann.get("info"), dict) or not isinstance(ann.get("language"), dict):
        raise UserValueError(f"{path} is not a CALVIN annotation dict with 'info' and 'language' entries", hint=_RECOPY)
    return ann


class CalvinReader:
    """Episode iterator over a CALVIN split directory.

    Args:
        root: the split directory (holding ``episode_*.npz`` and ``ep_start_end_ids.npy``).
        segments: ``"language"`` or ``"episodes"`` (see the module docstring).
        views: the camera arrays to read, in order (named without ``rgb_``), or ``{array: camera}``.
            Defaults to ``("rgb_static", "rgb_gripper")``.
        image_size: the common square size views are resized to. Defaults to 64.
        action: ``"rel_actions"`` (default) or ``"actions"`` (absolute).

    Examples:
        >>> reader = CalvinReader("calvin_debug_dataset/training", image_size=64)  # doctest: +SKIP
        >>> for frames, task, instruction in reader.iter_episodes(): ...
    """

    def __init__(
        self,
        root: str | Path,
        *,
        segments: Literal["language", "episodes"] = "language",
        views: Sequence[str] | Mapping[str, str] = ("rgb_static", "rgb_gripper"),
        image_size: int = 64,
        action: Literal["rel_actions", "actions"] = "rel_actions",
    ) -> None:
        self.root = Path(root)
        ids_path = self.root / "ep_start_end_ids.npy"
        if not ids_path.exists():
            raise UserFileNotFoundError(
                f"{ids_path} not found: {self.root} is not a CALVIN split directory "
                "(episode_XXXXXXX.npz files and ep_start_end_ids.npy)",
                hint="pass the split folder (task_D_D/training) or the dataset root")
        if segments not in ("language", "episodes"):
            raise UserValueError(f"segments={segments!r} is not a way to cut CALVIN", hint="pass language or episodes")
        if action not in ("rel_actions", "actions"):
            raise UserValueError(f"action={action!r} is not a CALVIN action", hint="pass rel_actions or actions")
        self.views, self.view_names = split_views(views, lambda v: v.removeprefix("rgb_"))
        check_views("calvin", self.view_names, where=str(self.root), mapping=dict(zip(self.views, self.view_names)))
        self.segments, self.image_size, self.action = segments, int(image_size), action
        with damaged_file(ids_path, what="episode index file", hint=_RECOPY):
            ids = np.load(ids_path, allow_pickle=False)
            self.episode_ids = ids.reshape(-1, 2).astype(np.int64)
        self.windows: list[tuple[int, int, str, str]] = []  # (start, end inclusive, task, instruction)
        if segments == "language":
            ann = load_calvin_language_annotations(self.root / "lang_annotations" / "auto_lang_ann.npy")
            if "indx" not in ann["info"] or "ann" not in ann["language"] or "task" not in ann["language"]:
                raise UserValueError(f"{self.root / 'lang_annotations' / 'auto_lang_ann.npy'} lacks info.indx, "
                                     "language.ann or language.task", hint=_RECOPY)
            indx, lang = ann["info"]["indx"], ann["language"]
            if not len(indx) == len(lang["ann"]) == len(lang["task"]):
                raise UserValueError(
                    f"auto_lang_ann.npy: {len(indx)} windows, {len(lang['ann'])} sentences, "
                    f"{len(lang['task'])} tasks: they must align", hint=_RECOPY
                )
            for (s, e), sentence, task in zip(indx, lang["ann"], lang["task"]):
                self.windows.append((int(s), int(e), str(task), str(sentence)))
        else:
            for s, e in self.episode_ids:
                self.windows.append((int(s), int(e), "play", "play freely in the scene"))
        self.tasks: list[str] = list(dict.fromkeys(w[2] for w in self.windows))

    def frame_path(self, frame_id: int) -> Path:
        return self.root / f"episode_{frame_id:07d}.npz"

    def _read_frame(self, frame_id: int) -> dict[str, np.ndarray]:
        path = self.frame_path(frame_id)
        if not path.exists():
            raise UserFileNotFoundError(f"frame file {path} is missing: the CALVIN split is incomplete", hint=_RECOPY)
        needed = [*self.views, "robot_obs", "scene_obs", self.action]
        with damaged_file(path, what="frame file", hint=_RECOPY):
            with np.load(path, allow_pickle=False) as z:
                files = list(z.files)
                arrays = {k: z[k] for k in needed if k in files}
        missing = [k for k in needed if k not in files]
        if missing:
            raise missing_key_error(f"{path} misses {missing}", files, noun="Arrays", user=True, hint=_RECOPY)
        return arrays

    def _resize(self, img: np.ndarray) -> torch.Tensor:
        # the env's resize (CalvinEnv(render_size="native") renders at these sizes): same pixels
        from edar_rl.envs.libs.calvin import resize_view

        return resize_view(torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1), self.image_size)

    def iter_episodes(self, max_episodes: int | None = None):
        """Yield ``(frames, task_name, instruction)``, ``frames`` a TensorDict ``[L]``."""
        for n, (start, end, task, sentence) in enumerate(self.windows):
            if max_episodes is not None and n >= max_episodes:
                return
            if end < start:
                raise UserValueError(f"CALVIN window ({start}, {end}) ends before it starts", hint=_RECOPY)
            frames = [self._read_frame(i) for i in range(start, end + 1)]
            for key in (*self.views, "robot_obs", "scene_obs", self.action):
                shapes = {f[key].shape for f in frames}
                if len(shapes) > 1 or (key in self.views and next(iter(shapes))[-1:] != (3,)):
                    raise UserValueError(f"the frames {start}..{end} of {self.root} hold {key!r} of shapes "
                                         f"{sorted(shapes)}", hint=_RECOPY)
            robot = torch.from_numpy(np.stack([f["robot_obs"] for f in frames]).astype(np.float32))
            scene = torch.from_numpy(np.stack([f["scene_obs"] for f in frames]).astype(np.float32))
            td = TensorDict(
                {
                    ACTION_KEY: torch.from_numpy(np.stack([f[self.action] for f in frames]).astype(np.float32)),
                    STATE_KEY: robot,
                    SIM_STATE_KEY: torch.cat([robot, scene], -1),
                    IMAGE_KEY: torch.stack([torch.stack([self._resize(f[v]) for v in self.views]) for f in frames]),
                },
                batch_size=[len(frames)],
            )
            yield td, task, sentence


def convert_calvin(
    root: str | Path,
    out_dir: str | Path,
    *,
    segments: Literal["language", "episodes"] = "language",
    views: Sequence[str] | Mapping[str, str] = ("rgb_static", "rgb_gripper"),
    image_size: int = 64,
    action: Literal["rel_actions", "actions"] = "rel_actions",
    max_episodes: int | None = None,
    overwrite: bool = False,
) -> Path:
    """Convert a CALVIN split directory into an edar_rl dataset directory.

    Args:
        root / segments / views / image_size / action: see :class:`CalvinReader`.
        out_dir: the edar_rl dataset to write.
        max_episodes: convert only the first windows.
        overwrite: replace an existing ``out_dir``.

    Returns:
        ``out_dir``.

    Examples:
        >>> convert_calvin("task_D_D/training", "data/calvin_D", image_size=64)  # doctest: +SKIP
    """
    reader = CalvinReader(root, segments=segments, views=views, image_size=image_size, action=action)
    instructions: dict[str, str] = {}
    writer = DatasetWriter(out_dir, overwrite=overwrite)
    try:
        for frames, task, sentence in reader.iter_episodes(max_episodes):
            instructions.setdefault(task, sentence)
            writer.add_episode(frames, task_id=reader.tasks.index(task), success=True, instruction=sentence)
        return writer.close(
            tasks=reader.tasks,
            instructions=[instructions.get(t, t.replace("_", " ")) for t in reader.tasks],
            views=reader.view_names,
            fps=CALVIN_FPS,
            source="calvin",
            view_mapping=dict(zip(reader.views, reader.view_names)),
            benchmark="calvin",
            collection={
                "root": str(reader.root),
                "segments": segments,
                "views": list(reader.views),
                "image_size": image_size,
                "action": action,
            },
        )
    except BaseException:
        writer.abort()
        raise
