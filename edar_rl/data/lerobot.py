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
-> a view of ``IMAGE_KEY`` named ``<cam>``, ``observation.state`` -> ``STATE_KEY``,
``observation.environment_state`` -> ``SIM_STATE_KEY``, ``action`` -> ``ACTION_KEY``. Tasks are
LeRobot's task strings (which are the instructions). Normalisation statistics are recomputed
from the converted frames (``meta/stats.json`` is not read), so every dataset's statistics come
from one code path, :class:`~edar_rl.normalization.NormalizationStats`.

Install: ``pip install "torch==2.13.0" -e ".[lerobot]"`` from the checkout (``pyarrow``, ``av``).
"""

from __future__ import annotations

import importlib.util
import io
import json
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

from edar_rl.data.format import DatasetWriter
from edar_rl.keys import ACTION_KEY, IMAGE_KEY, SIM_STATE_KEY, STATE_KEY, SUCCESS_KEY

__all__ = ["LeRobotLocalReader", "convert_lerobot", "decode_video"]

logger = logging.getLogger(__name__)

_has_pyarrow = importlib.util.find_spec("pyarrow") is not None
_has_av = importlib.util.find_spec("av") is not None
_INSTALL = 'pip install "torch==2.13.0" -e ".[lerobot]" from the edar_rl checkout (or: pip install pyarrow av)'


def _require(flag: bool, what: str) -> None:
    if not flag:
        raise ImportError(f"Reading LeRobot datasets needs {what}: {_INSTALL}")


def _read_parquet_rows(path: Path) -> list[dict[str, Any]]:
    import pyarrow.parquet as pq

    return pq.read_table(path).to_pylist()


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
        raise FileNotFoundError(f"Video file {path} is missing: the LeRobot dataset is incomplete.")
    frames, times = [], []
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        for i, frame in enumerate(container.decode(stream)):
            kw = {} if image_size is None else {"height": image_size[0], "width": image_size[1]}
            frames.append(frame.to_ndarray(format="rgb24", **kw))
            t = frame.time
            times.append(float(t) if t is not None else i / float(stream.average_rate or 1))
    if not frames:
        raise ValueError(f"Video file {path} has no decodable frame.")
    return np.stack(frames), np.asarray(times, dtype=np.float64)


class LeRobotLocalReader:
    """Episode iterator over a local LeRobot v2.1 / v3.0 dataset directory.

    Args:
        root: the dataset directory (the one holding ``meta/info.json``).
        camera_keys: LeRobot feature names of the views to read, in order (default: every
            ``video`` / ``image`` feature, in ``info.json`` order).
        state_key: the proprio feature. Defaults to ``"observation.state"``.
        action_key: the action feature. Defaults to ``"action"``.
        sim_state_key: the full-state feature, read when present. Defaults to
            ``"observation.environment_state"``.
        image_size: ``(H, W)`` (or one int) to resize views to while decoding; default native
            (all views must then share one size).

    Examples:
        >>> reader = LeRobotLocalReader("datasets/libero_10_lerobot", image_size=64)  # doctest: +SKIP
        >>> reader.version, reader.fps, reader.camera_keys
        (3, 10.0, ['observation.images.image', 'observation.images.wrist_image'])
        >>> for episode_index, frames, task_index in reader.iter_episodes(): ...
    """

    def __init__(
        self,
        root: str | Path,
        *,
        camera_keys: Sequence[str] | None = None,
        state_key: str = "observation.state",
        action_key: str = "action",
        sim_state_key: str | None = "observation.environment_state",
        image_size: int | tuple[int, int] | None = None,
    ) -> None:
        _require(_has_pyarrow, "pyarrow")
        self.root = Path(root)
        info_path = self.root / "meta" / "info.json"
        if not info_path.exists():
            raise FileNotFoundError(
                f"{info_path} not found: {self.root} is not a LeRobot dataset directory "
                "(expected meta/info.json, data/, videos/)."
            )
        with open(info_path) as f:
            self.info: dict[str, Any] = json.load(f)
        version = str(self.info.get("codebase_version", "")).lstrip("v")
        if not version:
            raise ValueError(f"{info_path} has no codebase_version: cannot tell v2.1 from v3.0.")
        self.version = int(version.split(".")[0])
        if self.version not in (2, 3):
            raise ValueError(f"LeRobot codebase_version {self.info['codebase_version']} is not supported (v2.x, v3.x).")
        self.fps = float(self.info["fps"])
        features: dict[str, Any] = self.info.get("features", {})
        visual = [k for k, v in features.items() if v.get("dtype") in ("video", "image")]
        self.camera_keys = list(camera_keys) if camera_keys is not None else visual
        unknown = [k for k in self.camera_keys if k not in visual]
        if unknown:
            raise KeyError(f"Camera features {unknown} not in {info_path}; visual features: {visual}.")
        for name, key in (("state_key", state_key), ("action_key", action_key)):
            if key not in features:
                raise KeyError(f"{name}={key!r} is not a feature of {self.root}; features: {sorted(features)}.")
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
        """``observation.images.top`` -> ``top``."""
        return [k.split(".")[-1] for k in self.camera_keys]

    # -- metadata ---------------------------------------------------------------------------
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
            with open(meta / "tasks.jsonl") as f:
                rows = [json.loads(line) for line in f if line.strip()]
            return {int(r["task_index"]): str(r["task"]) for r in rows}
        raise FileNotFoundError(f"No meta/tasks.parquet or meta/tasks.jsonl under {self.root}.")

    def _load_episodes(self) -> list[dict[str, Any]]:
        meta = self.root / "meta"
        rows: list[dict[str, Any]] = []
        if (meta / "episodes").is_dir():
            for f in sorted((meta / "episodes").rglob("*.parquet")):
                rows.extend(_read_parquet_rows(f))
        elif (meta / "episodes.jsonl").exists():
            with open(meta / "episodes.jsonl") as f:
                rows = [json.loads(line) for line in f if line.strip()]
        else:
            raise FileNotFoundError(f"No meta/episodes/ or meta/episodes.jsonl under {self.root}.")
        rows.sort(key=lambda r: int(r["episode_index"]))
        return rows

    def _load_frames(self) -> dict[str, np.ndarray]:
        import pyarrow as pa
        import pyarrow.parquet as pq

        files = sorted((self.root / "data").rglob("*.parquet"))
        if not files:
            raise FileNotFoundError(f"No parquet file under {self.root / 'data'}.")
        wanted = ["episode_index", "frame_index", "timestamp", "task_index", "index", self.state_key, self.action_key]
        wanted += [k for k in (self.sim_state_key, "next.success") if k]
        wanted += [k for k in self.camera_keys if self.features[k]["dtype"] == "image"]
        tables = []
        for f in files:
            schema = pq.read_schema(f)
            tables.append(pq.read_table(f, columns=[c for c in wanted if c in schema.names]))
        table = pa.concat_tables(tables)
        cols: dict[str, np.ndarray] = {}
        for name in table.column_names:
            col = table.column(name)
            if self.features.get(name, {}).get("dtype") == "image":
                cols[name] = np.asarray(col.to_pylist(), dtype=object)
            elif pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type) or pa.types.is_large_list(col.type):
                cols[name] = np.asarray(col.to_pylist(), dtype=np.float32)
            else:
                cols[name] = col.to_numpy()
        for need in ("episode_index", "timestamp", self.state_key, self.action_key):
            if need not in cols:
                raise KeyError(f"Column {need!r} missing from the parquet files of {self.root}; columns: {sorted(cols)}.")
        order = np.lexsort((cols["frame_index"] if "frame_index" in cols else cols["timestamp"], cols["episode_index"]))
        return {k: v[order] for k, v in cols.items()}

    # -- frames -----------------------------------------------------------------------------
    def _video_location(self, episode: dict[str, Any], key: str) -> tuple[Path, float]:
        template = self.info["video_path"]
        if self.version >= 3:
            path = template.format(
                video_key=key,
                chunk_index=int(episode[f"videos/{key}/chunk_index"]),
                file_index=int(episode[f"videos/{key}/file_index"]),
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
                    raise ValueError(
                        f"{path}: no frame within one period of timestamp "
                        f"{query[np.abs(times[nearest] - query).argmax()]:.3f}s (off by {err:.3f}s): "
                        "the video does not match the parquet timestamps."
                    )
                imgs = frames[nearest]
            views.append(torch.from_numpy(np.ascontiguousarray(imgs)).permute(0, 3, 1, 2))  # (L, 3, H, W)
        shapes = {tuple(v.shape[-2:]) for v in views}
        if len(shapes) > 1:
            raise ValueError(f"Views have different sizes {sorted(shapes)}: pass image_size to resize them to one.")
        return torch.stack(views, 1)  # (L, M, 3, H, W)

    def _decode_image(self, cell: Any) -> np.ndarray:
        from PIL import Image

        data = cell["bytes"] if isinstance(cell, dict) else cell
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
                raise ValueError(f"Episode {index} is listed in meta but has no frame in {self.root / 'data'}.")
            if "length" in episode and int(episode["length"]) != sel.size:
                raise ValueError(f"Episode {index}: meta says {episode['length']} frames, the parquet files hold {sel.size}.")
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
        camera_keys / state_key / action_key / sim_state_key / image_size: see
            :class:`LeRobotLocalReader`.
        max_episodes: convert only the first episodes (a quick look at a large dataset).
        overwrite: replace an existing ``out_dir``.

    Returns:
        ``out_dir``.

    Examples:
        >>> convert_lerobot("libero_10_lerobot", "data/libero_10", image_size=64)  # doctest: +SKIP
    """
    reader = LeRobotLocalReader(
        root,
        camera_keys=camera_keys,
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
                raise KeyError(f"task_index {task} is not in the tasks of {reader.root}: {sorted(reader.tasks)}.")
            success = bool(frames.get(SUCCESS_KEY).any()) if SUCCESS_KEY in frames.keys(True) else True
            writer.add_episode(frames, task_id=remap[task], success=success)
        instructions = [reader.tasks.get(t, f"task {t}") for t in task_ids]
        return writer.close(
            tasks=instructions,
            instructions=instructions,
            views=reader.view_names,
            fps=reader.fps,
            source=f"lerobot-v{reader.info['codebase_version'].lstrip('v')}",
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
