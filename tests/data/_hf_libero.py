"""A tiny dataset in the HuggingFace LIBERO dataset's layout, written without the ``lerobot`` package.

The layout of the LeRobot-format LIBERO dataset the paper trains on (``../shared/DESIGN.md``, "More
stack facts (2026-12-22)"): the two views as PNG images inside the parquet files (feature dtype
``image``, a ``{bytes, path}`` struct per cell), named ``observation.images.image`` (agentview) and
``observation.images.image2`` (wrist) -- or ``observation.images.wrist_image`` in the other ports --,
an 8-d ``observation.state``, a 7-d ``action``, 10 fps, tasks in ``meta/tasks.parquet`` (v3.0) or
``meta/tasks.jsonl`` (v2.1). Images are upright already (OpenVLA's preprocessing rotated them).
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

FPS = 10
LENGTHS = (7, 5)
TASKS = ["put the black bowl on the plate", "pick up the ketchup and place it in the basket"]
WRIST = {"image2": "observation.images.image2", "wrist_image": "observation.images.wrist_image"}


def view_image(view: int, frame: int, size: int) -> np.ndarray:
    """An upright, asymmetric ``(size, size, 3)`` image: the frame in channel 0, a ramp in 1, the view in 2."""
    img = np.zeros((size, size, 3), np.uint8)
    img[..., 0] = (11 * frame) % 256
    img[..., 1] = (np.arange(size)[:, None] * 7 + np.arange(size)[None, :]) % 256  # rows and columns differ
    img[..., 2] = 60 + 120 * view
    return img


def _png(img: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return buf.getvalue()


def _features(wrist_key: str, size: int) -> dict:
    image = {"dtype": "image", "shape": [size, size, 3], "names": ["height", "width", "channel"]}
    feats = {"observation.images.image": image, wrist_key: dict(image)}
    feats["observation.state"] = {"dtype": "float32", "shape": [8], "names": {"motors": [f"s{i}" for i in range(8)]}}
    feats["action"] = {"dtype": "float32", "shape": [7], "names": {"motors": [f"a{i}" for i in range(7)]}}
    feats["timestamp"] = {"dtype": "float32", "shape": [1], "names": None}
    for k in ("frame_index", "episode_index", "index", "task_index"):
        feats[k] = {"dtype": "int64", "shape": [1], "names": None}
    return feats


def _episode_table(ep: int, start: int, length: int, wrist_key: str, size: int):
    import pyarrow as pa

    rng = np.random.default_rng(ep)
    frames = range(start, start + length)
    state = rng.normal(size=(length, 8)).astype(np.float32)
    action = np.concatenate([np.arange(start, start + length, dtype=np.float32)[:, None],
                             rng.uniform(-1, 1, (length, 6)).astype(np.float32)], 1)
    cols = {
        "observation.images.image": pa.array([{"bytes": _png(view_image(0, f, size)), "path": None} for f in frames]),
        wrist_key: pa.array([{"bytes": _png(view_image(1, f, size)), "path": None} for f in frames]),
        "observation.state": pa.array(list(state), type=pa.list_(pa.float32(), 8)),
        "action": pa.array(list(action), type=pa.list_(pa.float32(), 7)),
        "timestamp": pa.array((np.arange(length) / FPS).astype(np.float32)),
        "frame_index": pa.array(np.arange(length, dtype=np.int64)),
        "episode_index": pa.array(np.full(length, ep, dtype=np.int64)),
        "index": pa.array(np.arange(start, start + length, dtype=np.int64)),
        "task_index": pa.array(np.full(length, ep % len(TASKS), dtype=np.int64)),
    }
    return pa.table(cols), state, action


def write_hf_libero(root: str | Path, *, version: str = "v3.0", wrist: str = "image2", size: int = 32) -> dict:
    """Write the dataset under ``root``; returns what a reader must find (``state``, ``action``, ``tasks``...).

    Args:
        root: the dataset folder to create.
        version: ``"v3.0"`` (the HuggingFace dataset's) or ``"v2.1"``.
        wrist: the wrist view's name, ``"image2"`` (the HuggingFace dataset's) or ``"wrist_image"``.
        size: the images' size (the real dataset's is 256).
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    root, wrist_key = Path(root), WRIST[wrist]
    (root / "meta").mkdir(parents=True)
    tables, states, actions, start, rows = [], [], [], 0, []
    for ep, length in enumerate(LENGTHS):
        table, state, action = _episode_table(ep, start, length, wrist_key, size)
        tables.append(table)
        states.append(state)
        actions.append(action)
        rows.append({"episode_index": ep, "tasks": [TASKS[ep % len(TASKS)]], "length": length,
                     "data/chunk_index": 0, "data/file_index": 0,
                     "dataset_from_index": start, "dataset_to_index": start + length})
        start += length
    info = {"codebase_version": version, "robot_type": "panda", "total_episodes": len(LENGTHS),
            "total_frames": start, "total_tasks": len(TASKS), "chunks_size": 1000, "fps": FPS,
            "splits": {"train": f"0:{len(LENGTHS)}"}, "video_path": None, "features": _features(wrist_key, size)}
    if version == "v3.0":
        info["data_path"] = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
        (root / "data/chunk-000").mkdir(parents=True)
        pq.write_table(pa.concat_tables(tables), root / "data/chunk-000/file-000.parquet")
        (root / "meta/episodes/chunk-000").mkdir(parents=True)
        pq.write_table(pa.Table.from_pylist(rows), root / "meta/episodes/chunk-000/file-000.parquet")
        pq.write_table(pa.table({"task_index": list(range(len(TASKS))), "task": TASKS}), root / "meta/tasks.parquet")
    else:
        info["data_path"] = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
        (root / "data/chunk-000").mkdir(parents=True)
        for ep, table in enumerate(tables):
            pq.write_table(table, root / f"data/chunk-000/episode_{ep:06d}.parquet")
        episodes = [{k: r[k] for k in ("episode_index", "tasks", "length")} for r in rows]
        (root / "meta/episodes.jsonl").write_text("".join(json.dumps(e) + "\n" for e in episodes))
        (root / "meta/tasks.jsonl").write_text("".join(json.dumps({"task_index": i, "task": t}) + "\n"
                                                       for i, t in enumerate(TASKS)))
    (root / "meta/info.json").write_text(json.dumps(info, indent=2))
    return {"state": np.concatenate(states), "action": np.concatenate(actions), "tasks": TASKS,
            "lengths": list(LENGTHS), "size": size}
