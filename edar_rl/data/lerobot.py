"""Read LeRobot-format datasets (v2.1 and v3.0) from a local directory into the edar_rl format.

LeRobot is how the paper's LIBERO and CALVIN data are distributed
(https://github.com/huggingface/lerobot). A dataset directory holds::

    meta/info.json                  # codebase_version, fps, features, data_path / video_path templates
    v2.1: data/chunk-000/episode_000000.parquet
          videos/chunk-000/<video_key>/episode_000000.mp4
          meta/episodes.jsonl, meta/tasks.jsonl, meta/stats.json
    v3.0: data/chunk-000/file-000.parquet          (many episodes per file)
          videos/<video_key>/chunk-000/file-000.mp4 (episodes back to back)
          meta/episodes/chunk-000/file-000.parquet  (lengths, video file + from_timestamp)
          meta/tasks.parquet

Why not :class:`torchrl.data.datasets.LeRobotExperienceReplay`: in torchrl 0.15 its directory
reader always goes through ``huggingface_hub.snapshot_download`` (no local root), and it decodes
video with torchcodec only, which needs system FFmpeg libraries. This reader follows the same
on-disk format (and the same v3 episode/video bookkeeping) with ``pyarrow`` for the parquet
files and PyAV -- which bundles FFmpeg -- for the videos, and writes our dataset format, whose
chunk sampler gives the future frame ``X_{t+H}`` that stage 1 needs.

LeRobot's dotted names are converted here, at the dataset boundary: ``observation.images.<cam>``
-> a view of ``IMAGE_KEY`` named ``<cam>`` (or what the ``views`` mapping names it), ``observation.state`` -> ``STATE_KEY``,
``observation.environment_state`` -> ``SIM_STATE_KEY``, ``action`` -> ``ACTION_KEY``. Tasks are
LeRobot's task strings (which are the instructions). Normalisation statistics are recomputed
from the converted frames (``meta/stats.json`` is not read), so every dataset's statistics come
from one code path, :class:`~edar_rl.normalization.NormalizationStats`.

**View names.** A model's views are rendered by name at evaluation, so a dataset whose views are a
simulator's cameras must carry the camera names. ``views={image: agentview, image2:
robot0_eye_in_hand}`` (``edar-rl convert ... views={...}``; keys are LeRobot's short names or the
full ``observation.images.*`` features) reads those features, in that order, under those names,
and ``meta.json`` keeps the mapping (``view_mapping``). Left unset, a dataset recognised as
LIBERO's (views named ``image`` / ``image2`` / ``wrist_image``, LeRobot's LIBERO names: the
HuggingFace LIBERO dataset the paper trains on, and its ports) is mapped with
:data:`~edar_rl.envs.cameras.LEROBOT_LIBERO_VIEWS`, and other datasets keep LeRobot's names; a
list (``views=[image, image2]``) selects views and keeps their names. The mapped names are
checked against the simulator's cameras before anything is written
(:func:`~edar_rl.envs.cameras.check_views`).

**Damaged files.** Every file is parsed inside :func:`~edar_rl.errors.damaged_file`, and every
inconsistency between them (an episode without frames, a video shorter than its timestamps...)
is a :class:`~edar_rl.errors.UserError`: ``edar-rl convert`` answers a damaged dataset in one
line naming the file, not with a traceback.

Install: ``pip install "torch==2.13.0" -e ".[lerobot]"`` from the checkout (``pyarrow``, ``av``);
the ``libero`` extra brings both too, so LIBERO's own environment reads LeRobot's LIBERO datasets.
"""

from __future__ import annotations

import importlib.util
import io
import json
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

from edar_rl.data.format import DatasetWriter
from edar_rl.envs.cameras import LEROBOT_LIBERO_VIEWS, check_views, lerobot_benchmark, split_views
from edar_rl.errors import UserFileNotFoundError, UserKeyError, UserValueError, damaged_file
from edar_rl.keys import ACTION_KEY, IMAGE_KEY, SIM_STATE_KEY, STATE_KEY, SUCCESS_KEY

__all__ = ["LeRobotLocalReader", "convert_lerobot", "decode_video"]

logger = logging.getLogger(__name__)

_has_pyarrow = importlib.util.find_spec("pyarrow") is not None
_has_av = importlib.util.find_spec("av") is not None
_INSTALL = 'pip install "torch==2.13.0" -e ".[lerobot]" from the edar_rl checkout (or: pip install pyarrow av)'
_REDOWNLOAD = "the LeRobot dataset is damaged: download (or write) it again"


def _require(flag: bool, what: str) -> None:
    if not flag:
        raise ImportError(f"Reading LeRobot datasets needs {what}: {_INSTALL}")


def _read_parquet_rows(path: Path) -> list[dict[str, Any]]:
    import pyarrow.parquet as pq

    with damaged_file(path, what="parquet file", hint=_REDOWNLOAD):
        return pq.read_table(path).to_pylist()


def _read_jsonl(path: Path) -> list[Any]:
    with damaged_file(path, what="JSON-lines file", hint=_REDOWNLOAD):
        with open(path) as f:
            return [json.loads(line) for line in f if line.strip()]


def _rows_with(rows: list[Any], fields: tuple[str, ...], path: Path) -> list[dict[str, Any]]:
    # a JSON line that is not an object, or a row without a field every reader needs
    for row in rows:
        if not isinstance(row, dict) or any(f not in row for f in fields):
            raise UserValueError(f"{path} has a row without {list(fields)}: {str(row)[:80]}", hint=_REDOWNLOAD)
    return rows


def decode_video(path: str | Path, image_size: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Decode every frame of a video file with PyAV.

    Args:
        path: the video file.
        image_size: ``(H, W)`` to resize to while decoding (FFmpeg's scaler), or native size.

    Returns:
        ``(frames, times)``: uint8 ``[F, H, W, 3]`` RGB frames and their presentation times in
        seconds ``[F]``.
    """
    _require(_has_av, "PyAV")
    import av

    path = Path(path)
    if not path.exists():
        raise UserFileNotFoundError(f"video file {path} is missing: the LeRobot dataset is incomplete",
                                    hint="download (or write) the dataset again")
    frames, times = [], []
    with damaged_file(path, what="video file", hint=_REDOWNLOAD):
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            for i, frame in enumerate(container.decode(stream)):
                kw = {} if image_size is None else {"height": image_size[0], "width": image_size[1]}
                frames.append(frame.to_ndarray(format="rgb24", **kw))
                t = frame.time
                times.append(float(t) if t is not None else i / float(stream.average_rate or 1))
    if not frames:
        raise UserValueError(f"video file {path} has no decodable frame", hint=_REDOWNLOAD)
    return np.stack(frames), np.asarray(times, dtype=np.float64)


class LeRobotLocalReader:
    """Episode iterator over a local LeRobot v2.1 / v3.0 dataset directory.

    Args:
        root: the dataset directory (the one holding ``meta/info.json``).
        camera_keys: LeRobot feature names of the views to read, in order (default: every
            ``video`` / ``image`` feature, in ``info.json`` order), under their short names.
        views: ``{view: name}`` (read those views, in order, under those names; a view is a short
            name, ``image2``, or a feature, ``observation.images.image2``), or a sequence of views
            (their own names). Default: LeRobot's LIBERO names mapped onto LIBERO's cameras when
            :attr:`benchmark` is ``"libero"``, other names kept (see the module docstring).
            Exclusive with ``camera_keys``.
        benchmark: the simulator whose cameras the views are (``"libero"``...); default: ``"libero"``
            when the views tell (:func:`~edar_rl.envs.cameras.lerobot_benchmark`), else unknown. The
            view names are checked against its cameras.
        state_key: the proprio feature. Defaults to ``"observation.state"``.
        action_key: the action feature. Defaults to ``"action"``.
        sim_state_key: the full-state feature, read when present. Defaults to
            ``"observation.environment_state"``.
        image_size: ``(H, W)`` (or one int) to resize views to while decoding; default native
            (all views must then share one size).

    Raises:
        UserError: the folder is not a LeRobot dataset, a file is damaged, a feature or view is not
            in it, or a view name is not a camera of :attr:`benchmark`.

    Examples:
        >>> reader = LeRobotLocalReader("datasets/libero_10_lerobot", image_size=64)  # doctest: +SKIP
        >>> reader.version, reader.fps, reader.camera_keys
        (3, 10.0, ['observation.images.image', 'observation.images.wrist_image'])
        >>> reader.view_names, reader.view_mapping
        (['agentview', 'robot0_eye_in_hand'], {'image': 'agentview', 'wrist_image': 'robot0_eye_in_hand'})
        >>> for episode_index, frames, task_index in reader.iter_episodes(): ...
    """

    def __init__(
        self,
        root: str | Path,
        *,
        camera_keys: Sequence[str] | None = None,
        views: Mapping[str, str] | Sequence[str] | None = None,
        benchmark: str | None = None,
        state_key: str = "observation.state",
        action_key: str = "action",
        sim_state_key: str | None = "observation.environment_state",
        image_size: int | tuple[int, int] | None = None,
    ) -> None:
        _require(_has_pyarrow, "pyarrow")
        self.root = Path(root)
        self.info: dict[str, Any] = self._load_info()
        info_path = self.root / "meta" / "info.json"
        version = str(self.info.get("codebase_version", "")).lstrip("v")
        if not version or not version.split(".")[0].isdigit():
            raise UserValueError(f"{info_path} has no codebase_version (got {self.info.get('codebase_version')!r}): "
                                 "cannot tell v2.1 from v3.0", hint=_REDOWNLOAD)
        self.version = int(version.split(".")[0])
        if self.version not in (2, 3):
            raise UserValueError(f"LeRobot codebase_version {self.info['codebase_version']} is not supported",
                                 hint="convert v2.x or v3.x datasets (LeRobot's own tools upgrade older ones)")
        try:
            self.fps = float(self.info["fps"])
        except (KeyError, TypeError, ValueError):
            raise UserValueError(f"{info_path} has no number under 'fps' (got {self.info.get('fps')!r})",
                                 hint=_REDOWNLOAD) from None
        features = self.info.get("features")
        if not isinstance(features, dict) or not all(isinstance(v, dict) for v in features.values()):
            raise UserValueError(f"{info_path} has no 'features' table of feature descriptions", hint=_REDOWNLOAD)
        visual = [k for k, v in features.items() if v.get("dtype") in ("video", "image")]
        self.camera_keys, names = self._choose_views(visual, camera_keys, views)
        short = [k.split(".")[-1] for k in self.camera_keys]
        self.benchmark = benchmark or lerobot_benchmark(visual, names if views is not None else ())
        if views is None and self.benchmark == "libero":
            names = [LEROBOT_LIBERO_VIEWS.get(n, n) for n in names]  # LeRobot's LIBERO names: the env's cameras
        self._view_names = names
        self.view_mapping: dict[str, str] = dict(zip(short, names))
        try:
            check_views(self.benchmark, names, where=str(self.root), mapping=self.view_mapping)
        except UserValueError as err:
            if benchmark is not None:
                raise
            # the benchmark was told by the view names: say how to drop the check when that guess is wrong
            raise UserValueError(err.what, hint=f"{err.hint} (a dataset that is not LIBERO's: pass benchmark=none)") \
                from None
        for name, key in (("state_key", state_key), ("action_key", action_key)):
            if key not in features:
                raise UserKeyError(f"{name}={key!r} is not a feature of {self.root}",
                                   hint=f"pass one of its features: {sorted(features)}")
        self.state_key, self.action_key = state_key, action_key
        self.sim_state_key = sim_state_key if sim_state_key in features else None
        self.features = features
        if isinstance(image_size, int):
            image_size = (image_size, image_size)
        self.image_size = tuple(image_size) if image_size is not None else None
        self.tasks = self._load_tasks()
        self.episodes = self._load_episodes()
        self._frames = self._load_frames()
        self._video_cache: dict[str, tuple[str, np.ndarray, np.ndarray]] = {}

    @property
    def view_names(self) -> list[str]:
        """The converted views' names: ``observation.images.top`` -> ``top``, or what ``views`` maps it to."""
        return list(self._view_names)

    # -- metadata ---------------------------------------------------------------------------
    def _load_info(self) -> dict[str, Any]:
        info_path = self.root / "meta" / "info.json"
        if not self.root.exists():
            raise UserFileNotFoundError(f"{self.root} does not exist",
                                        hint="pass the LeRobot dataset folder (the one holding meta/info.json)")
        if not info_path.is_file():
            raise UserFileNotFoundError(
                f"{info_path} not found: {self.root} is not a LeRobot dataset directory (meta/info.json, data/, "
                "videos/)", hint="pass the LeRobot dataset folder, or format=auto to detect what it holds")
        with damaged_file(info_path, what="LeRobot metadata file", hint=_REDOWNLOAD):
            info = json.loads(info_path.read_text())
        if not isinstance(info, dict):
            raise UserValueError(f"{info_path} holds a JSON {type(info).__name__}, not LeRobot's info object",
                                 hint=_REDOWNLOAD)
        return info

    def _choose_views(self, visual: list[str], camera_keys, views) -> tuple[list[str], list[str]]:
        """The features to read and their names, from ``camera_keys`` or ``views`` (see the class)."""
        info_path = self.root / "meta" / "info.json"
        if camera_keys is not None and views is not None:
            raise UserValueError("camera_keys and views both choose the views",
                                 hint="pass views= alone (a mapping names them too)")
        if views is None:
            keys = list(camera_keys) if camera_keys is not None else visual
            unknown = [k for k in keys if k not in visual]
            if unknown:
                raise UserKeyError(f"camera features {unknown} are not in {info_path}",
                                   hint=f"pass some of its visual features: {visual}")
            return keys, [k.split(".")[-1] for k in keys]
        sources, names = split_views(views, lambda v: v.split(".")[-1])
        by_short: dict[str, list[str]] = {}
        for k in visual:
            by_short.setdefault(k.split(".")[-1], []).append(k)
        keys = []
        for source in sources:
            match = [source] if source in visual else by_short.get(source, [])
            if len(match) != 1:
                why = "names two features" if match else "is not a view"
                raise UserKeyError(f"views.{source} {why} of {self.root}",
                                   hint=f"its views: {sorted(by_short)} (or the features {visual})")
            keys.append(match[0])
        return keys, names

    def _load_tasks(self) -> dict[int, str]:
        meta = self.root / "meta"
        if (meta / "tasks.parquet").exists():
            out = {}
            for row in _read_parquet_rows(meta / "tasks.parquet"):
                text = row.get("task", row.get("__index_level_0__"))
                if "task_index" in row and isinstance(text, str):
                    out[int(row["task_index"])] = text
            return out
        if (meta / "tasks.jsonl").exists():
            rows = _rows_with(_read_jsonl(meta / "tasks.jsonl"), ("task_index", "task"), meta / "tasks.jsonl")
            return {int(r["task_index"]): str(r["task"]) for r in rows}
        raise UserFileNotFoundError(f"no meta/tasks.parquet or meta/tasks.jsonl under {self.root}",
                                    hint="the LeRobot dataset is incomplete: download (or write) it again")

    def _load_episodes(self) -> list[dict[str, Any]]:
        meta = self.root / "meta"
        rows: list[dict[str, Any]] = []
        if (meta / "episodes").is_dir():
            for f in sorted((meta / "episodes").rglob("*.parquet")):
                rows.extend(_rows_with(_read_parquet_rows(f), ("episode_index",), f))
        elif (meta / "episodes.jsonl").exists():
            rows = _rows_with(_read_jsonl(meta / "episodes.jsonl"), ("episode_index",), meta / "episodes.jsonl")
        else:
            raise UserFileNotFoundError(f"no meta/episodes/ or meta/episodes.jsonl under {self.root}",
                                        hint="the LeRobot dataset is incomplete: download (or write) it again")
        rows.sort(key=lambda r: int(r["episode_index"]))
        return rows

    def _load_frames(self) -> dict[str, np.ndarray]:
        import pyarrow as pa
        import pyarrow.parquet as pq

        files = sorted((self.root / "data").rglob("*.parquet"))
        if not files:
            raise UserFileNotFoundError(f"no parquet file under {self.root / 'data'}",
                                        hint="the LeRobot dataset is incomplete: download (or write) it again")
        wanted = ["episode_index", "frame_index", "timestamp", "task_index", "index", self.state_key, self.action_key]
        wanted += [k for k in (self.sim_state_key, "next.success") if k]
        wanted += [k for k in self.camera_keys if self.features[k]["dtype"] == "image"]
        tables = []
        for f in files:
            with damaged_file(f, what="parquet file", hint=_REDOWNLOAD):
                schema = pq.read_schema(f)
                tables.append(pq.read_table(f, columns=[c for c in wanted if c in schema.names]))
        with damaged_file(self.root / "data", what="the parquet files of", hint=_REDOWNLOAD):
            table = pa.concat_tables(tables)  # files with different columns or types do not concatenate
        cols: dict[str, np.ndarray] = {}
        for name in table.column_names:
            col = table.column(name)
            if self.features.get(name, {}).get("dtype") == "image":
                cols[name] = np.asarray(col.to_pylist(), dtype=object)
            elif pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type) or pa.types.is_large_list(col.type):
                with damaged_file(self.root / "data", what=f"column {name!r} (rows of one length) of", hint=_REDOWNLOAD):
                    cols[name] = np.asarray(col.to_pylist(), dtype=np.float32)
            else:
                cols[name] = col.to_numpy()
        for need in ("episode_index", "timestamp", self.state_key, self.action_key):
            if need not in cols:
                raise UserKeyError(f"column {need!r} is missing from the parquet files of {self.root} "
                                   f"(columns: {sorted(cols)})", hint=_REDOWNLOAD)
        order = np.lexsort((cols["frame_index"] if "frame_index" in cols else cols["timestamp"], cols["episode_index"]))
        return {k: v[order] for k, v in cols.items()}

    # -- frames -----------------------------------------------------------------------------
    def _video_location(self, episode: dict[str, Any], key: str) -> tuple[Path, float]:
        template = self.info.get("video_path")
        if not isinstance(template, str):
            raise UserValueError(f"{self.root / 'meta' / 'info.json'} has no 'video_path' template for the video "
                                 f"feature {key!r}", hint=_REDOWNLOAD)
        if self.version >= 3:
            fields = [f"videos/{key}/chunk_index", f"videos/{key}/file_index"]
            if any(episode.get(f) is None for f in fields):
                raise UserKeyError(f"the episode metadata of episode {episode['episode_index']} under "
                                   f"{self.root / 'meta' / 'episodes'} lacks {fields}", hint=_REDOWNLOAD)
            path = template.format(
                video_key=key,
                chunk_index=int(episode[fields[0]]),
                file_index=int(episode[fields[1]]),
            )
            return self.root / path, float(episode.get(f"videos/{key}/from_timestamp", 0.0))
        index = int(episode["episode_index"])
        chunk = index // int(self.info.get("chunks_size", 1000))
        path = template.format(episode_chunk=chunk, video_key=key, episode_index=index)
        return self.root / path, 0.0

    def _decoded(self, camera: str, path: Path) -> tuple[np.ndarray, np.ndarray]:
        # v3 packs consecutive episodes in one file: keep the last decoded file per camera.
        cached = self._video_cache.get(camera)
        if cached is None or cached[0] != str(path):
            frames, times = decode_video(path, self.image_size)
            cached = self._video_cache[camera] = (str(path), frames, times)
        return cached[1], cached[2]

    def _views_of_episode(self, episode: dict[str, Any], sel: np.ndarray) -> torch.Tensor:
        timestamps = self._frames["timestamp"][sel].astype(np.float64)
        views = []
        for key in self.camera_keys:
            if self.features[key]["dtype"] == "image":
                imgs = np.stack([self._decode_image(x) for x in self._frames[key][sel]])
            else:
                path, offset = self._video_location(episode, key)
                frames, times = self._decoded(key, path)
                query = timestamps + offset
                pos = np.clip(np.searchsorted(times, query), 1, len(times) - 1)
                nearest = np.where(np.abs(times[pos - 1] - query) <= np.abs(times[pos] - query), pos - 1, pos)
                err = np.abs(times[nearest] - query).max()
                if err > 1.0 / self.fps:
                    raise UserValueError(
                        f"{path}: no frame within one period of timestamp "
                        f"{query[np.abs(times[nearest] - query).argmax()]:.3f}s (off by {err:.3f}s): "
                        "the video does not match the parquet timestamps", hint=_REDOWNLOAD
                    )
                imgs = frames[nearest]
            views.append(torch.from_numpy(np.ascontiguousarray(imgs)).permute(0, 3, 1, 2))  # (L, 3, H, W)
        shapes = {tuple(v.shape[-2:]) for v in views}
        if len(shapes) > 1:
            raise UserValueError(f"the views have different sizes {sorted(shapes)}",
                                 hint="pass image_size=N to resize them to one")
        return torch.stack(views, 1)  # (L, M, 3, H, W)

    def _decode_image(self, cell: Any) -> np.ndarray:
        from PIL import Image

        data = cell.get("bytes") if isinstance(cell, dict) else cell
        if not isinstance(data, bytes):
            raise UserValueError(f"an image cell of {self.root / 'data'} holds no image bytes (got {type(data).__name__})",
                                 hint=_REDOWNLOAD)
        with damaged_file(self.root / "data", what="an image in the parquet files of", hint=_REDOWNLOAD):
            img = Image.open(io.BytesIO(data)).convert("RGB")
        if self.image_size is not None:
            img = img.resize((self.image_size[1], self.image_size[0]), Image.BILINEAR)
        return np.asarray(img)

    def iter_episodes(self, max_episodes: int | None = None):
        """Yield ``(episode_index, frames, task_index)`` per episode, ``frames`` a TensorDict ``[L]``."""
        ep_col = self._frames["episode_index"]
        for n, episode in enumerate(self.episodes):
            if max_episodes is not None and n >= max_episodes:
                return
            index = int(episode["episode_index"])
            sel = np.nonzero(ep_col == index)[0]
            if sel.size == 0:
                raise UserValueError(f"episode {index} is listed in {self.root / 'meta'} but has no frame in "
                                     f"{self.root / 'data'}", hint=_REDOWNLOAD)
            if "length" in episode and int(episode["length"]) != sel.size:
                raise UserValueError(f"episode {index}: {self.root / 'meta'} says {episode['length']} frames, the "
                                     f"parquet files hold {sel.size}", hint=_REDOWNLOAD)
            td = TensorDict(
                {
                    ACTION_KEY: torch.from_numpy(self._frames[self.action_key][sel]),
                    STATE_KEY: torch.from_numpy(self._frames[self.state_key][sel]),
                },
                batch_size=[sel.size],
            )
            if self.sim_state_key is not None:
                td.set(SIM_STATE_KEY, torch.from_numpy(self._frames[self.sim_state_key][sel]))
            if "next.success" in self._frames:
                td.set(SUCCESS_KEY, torch.from_numpy(self._frames["next.success"][sel].astype(bool)).unsqueeze(-1))
            if self.camera_keys:
                td.set(IMAGE_KEY, self._views_of_episode(episode, sel))
            task = int(self._frames["task_index"][sel[0]]) if "task_index" in self._frames else 0
            yield index, td, task


def convert_lerobot(
    root: str | Path,
    out_dir: str | Path,
    *,
    camera_keys: Sequence[str] | None = None,
    views: Mapping[str, str] | Sequence[str] | None = None,
    benchmark: str | None = None,
    image_size: int | tuple[int, int] | None = None,
    state_key: str = "observation.state",
    action_key: str = "action",
    sim_state_key: str | None = "observation.environment_state",
    max_episodes: int | None = None,
    overwrite: bool = False,
) -> Path:
    """Convert a local LeRobot v2.1 / v3.0 dataset into an edar_rl dataset directory.

    Args:
        root: the LeRobot dataset directory.
        out_dir: the edar_rl dataset to write.
        camera_keys / views / benchmark / state_key / action_key / sim_state_key / image_size: see
            :class:`LeRobotLocalReader` (``views``, ``benchmark``: the views' names, stored in
            ``meta.json`` as ``view_mapping`` and ``benchmark``).
        max_episodes: convert only the first episodes (a quick look at a large dataset).
        overwrite: replace an existing ``out_dir``.

    Returns:
        ``out_dir``.

    Examples:
        >>> convert_lerobot("libero_10_lerobot", "data/libero_10", image_size=128)  # doctest: +SKIP
        >>> convert_lerobot("libero", "data/libero", image_size=128,  # doctest: +SKIP
        ...                 views={"image": "agentview", "image2": "robot0_eye_in_hand"})
    """
    reader = LeRobotLocalReader(
        root,
        camera_keys=camera_keys,
        views=views,
        benchmark=benchmark,
        state_key=state_key,
        action_key=action_key,
        sim_state_key=sim_state_key,
        image_size=image_size,
    )
    task_ids = sorted(reader.tasks)
    if not task_ids:
        task_ids = [0]
    remap = {t: i for i, t in enumerate(task_ids)}
    writer = DatasetWriter(out_dir, overwrite=overwrite)
    try:
        for _, frames, task in reader.iter_episodes(max_episodes):
            if task not in remap:
                raise UserKeyError(f"task_index {task} is not in the tasks of {reader.root} ({sorted(reader.tasks)})",
                                   hint=_REDOWNLOAD)
            success = bool(frames.get(SUCCESS_KEY).any()) if SUCCESS_KEY in frames.keys(True) else True
            writer.add_episode(frames, task_id=remap[task], success=success)
        instructions = [reader.tasks.get(t, f"task {t}") for t in task_ids]
        return writer.close(
            tasks=instructions,
            instructions=instructions,
            views=reader.view_names,
            fps=reader.fps,
            source=f"lerobot-v{reader.info['codebase_version'].lstrip('v')}",
            view_mapping=reader.view_mapping,
            benchmark=reader.benchmark,
            collection={
                "root": str(reader.root),
                "camera_keys": reader.camera_keys,
                "state_key": state_key,
                "action_key": action_key,
                "sim_state_key": reader.sim_state_key,
                "image_size": list(reader.image_size) if reader.image_size else None,
                "robot_type": reader.info.get("robot_type"),
            },
        )
    except BaseException:
        writer.abort()
        raise
