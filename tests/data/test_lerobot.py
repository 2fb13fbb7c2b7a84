"""LeRobot v2.1 / v3.0 local reader, on tiny datasets written here in the exact on-disk layout."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
av = pytest.importorskip("av")

from edar_rl.data.chunks import ChunkDataset  # noqa: E402
from edar_rl.data.format import EdarDataset  # noqa: E402
from edar_rl.data.lerobot import LeRobotLocalReader, convert_lerobot  # noqa: E402
from edar_rl.keys import (  # noqa: E402
    ACTION_CHUNK_KEY,
    ACTION_KEY,
    FUTURE_IMAGE_KEY,
    IMAGE_KEY,
    INDEX_KEY,
    STATE_KEY,
    TASK_KEY,
)

FPS = 10
LENGTHS = (6, 9)
TASKS = ["put the bowl on the plate", "open the drawer"]
CAMS = {"observation.images.top": 64, "observation.images.wrist": 48}


def gray(cam: str, index: np.ndarray) -> np.ndarray:
    # one gray level per (camera, global frame): survives lossy encoding within a few levels
    return 10 + 7 * index + (100 if cam.endswith("wrist") else 0)


def write_mp4(path: Path, levels: np.ndarray, size: int, codec: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as container:
        stream = container.add_stream(codec, rate=FPS)
        stream.width = stream.height = size
        stream.pix_fmt = "yuv420p"
        for level in levels:
            img = np.full((size, size, 3), level, dtype=np.uint8)
            for packet in stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def frame_table(rng, ep: int, start: int, length: int) -> dict:
    return {
        "observation.state": rng.normal(size=(length, 8)).astype(np.float32),
        "action": np.concatenate(
            [np.arange(start, start + length, dtype=np.float32)[:, None], rng.normal(size=(length, 6)).astype(np.float32)], 1
        ),
        "timestamp": (np.arange(length) / FPS).astype(np.float32),
        "frame_index": np.arange(length, dtype=np.int64),
        "episode_index": np.full(length, ep, dtype=np.int64),
        "index": np.arange(start, start + length, dtype=np.int64),
        "task_index": np.full(length, ep % 2, dtype=np.int64),
    }


def to_arrow(cols: dict) -> "pa.Table":
    arrays = {}
    for k, v in cols.items():
        arrays[k] = pa.array(list(v), type=pa.list_(pa.float32())) if v.ndim == 2 else pa.array(v)
    return pa.table(arrays)


def features() -> dict:
    feats = {
        k: {"dtype": "video", "shape": [s, s, 3], "names": ["height", "width", "channels"], "info": {"video.fps": FPS}}
        for k, s in CAMS.items()
    }
    feats["observation.state"] = {"dtype": "float32", "shape": [8], "names": None}
    feats["action"] = {"dtype": "float32", "shape": [7], "names": None}
    for k in ("timestamp",):
        feats[k] = {"dtype": "float32", "shape": [1], "names": None}
    for k in ("frame_index", "episode_index", "index", "task_index"):
        feats[k] = {"dtype": "int64", "shape": [1], "names": None}
    return feats


def write_v21(root: Path) -> None:
    rng = np.random.default_rng(0)
    start = 0
    episodes = []
    for ep, length in enumerate(LENGTHS):
        cols = frame_table(rng, ep, start, length)
        path = root / f"data/chunk-000/episode_{ep:06d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(to_arrow(cols), path)
        for cam, size in CAMS.items():
            write_mp4(root / f"videos/chunk-000/{cam}/episode_{ep:06d}.mp4", gray(cam, cols["index"]), size, "libx264")
        episodes.append({"episode_index": ep, "tasks": [TASKS[ep % 2]], "length": length})
        start += length
    meta = root / "meta"
    meta.mkdir(parents=True)
    info = {
        "codebase_version": "v2.1",
        "robot_type": "panda",
        "total_episodes": len(LENGTHS),
        "total_frames": sum(LENGTHS),
        "total_tasks": 2,
        "chunks_size": 1000,
        "fps": FPS,
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        "features": features(),
    }
    (meta / "info.json").write_text(json.dumps(info))
    (meta / "episodes.jsonl").write_text("\n".join(json.dumps(e) for e in episodes) + "\n")
    (meta / "tasks.jsonl").write_text("\n".join(json.dumps({"task_index": i, "task": t}) for i, t in enumerate(TASKS)))
    (meta / "stats.json").write_text(json.dumps({"action": {"mean": [0.0] * 7}}))


def write_v30(root: Path) -> None:
    rng = np.random.default_rng(0)
    tables, start, rows = [], 0, []
    for ep, length in enumerate(LENGTHS):
        cols = frame_table(rng, ep, start, length)
        tables.append(to_arrow(cols))
        row = {
            "episode_index": ep,
            "tasks": [TASKS[ep % 2]],
            "length": length,
            "data/chunk_index": 0,
            "data/file_index": 0,
            "dataset_from_index": start,
            "dataset_to_index": start + length,
        }
        for cam in CAMS:
            row |= {
                f"videos/{cam}/chunk_index": 0,
                f"videos/{cam}/file_index": 0,
                f"videos/{cam}/from_timestamp": start / FPS,
                f"videos/{cam}/to_timestamp": (start + length) / FPS,
            }
        rows.append(row)
        start += length
    path = root / "data/chunk-000/file-000.parquet"
    path.parent.mkdir(parents=True)
    pq.write_table(pa.concat_tables(tables), path)
    for cam, size in CAMS.items():
        # both episodes back to back in one AV1 file, LeRobot's default codec
        write_mp4(root / f"videos/{cam}/chunk-000/file-000.mp4", gray(cam, np.arange(start)), size, "libsvtav1")
    meta = root / "meta"
    (meta / "episodes/chunk-000").mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(rows), meta / "episodes/chunk-000/file-000.parquet")
    pq.write_table(pa.table({"task_index": [0, 1], "task": TASKS}), meta / "tasks.parquet")
    info = {
        "codebase_version": "v3.0",
        "robot_type": "panda",
        "total_episodes": len(LENGTHS),
        "total_frames": sum(LENGTHS),
        "total_tasks": 2,
        "chunks_size": 1000,
        "fps": FPS,
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": features(),
    }
    (meta / "info.json").write_text(json.dumps(info))


@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
class TestLeRobotLocalReader:
    def test_convert_and_sample(self, tmp_path, version):
        root = tmp_path / "lerobot"
        (write_v21 if version == "v2.1" else write_v30)(root)
        reader = LeRobotLocalReader(root, image_size=32)
        assert reader.version == int(version[1]) and reader.view_names == ["top", "wrist"]
        out = convert_lerobot(root, tmp_path / "ds", image_size=32)
        ds = EdarDataset(out)
        m = ds.meta
        assert m.num_frames == sum(LENGTHS) and [e.length for e in m.episodes] == list(LENGTHS)
        assert m.views == ["top", "wrist"] and m.image_size == [32, 32] and m.fps == FPS
        assert m.instructions == TASKS and m.source == f"lerobot-{version}"
        assert ds.frames[TASK_KEY].tolist() == [0] * 6 + [1] * 9
        assert ds.frames[ACTION_KEY][:, 0].tolist() == list(range(sum(LENGTHS)))
        assert ds.frames[STATE_KEY].shape == (15, 8)
        img = ds.frames[IMAGE_KEY].float()  # (T, 2, 3, 32, 32)
        expect_top = torch.tensor(gray("top", np.arange(15)), dtype=torch.float32)
        expect_wrist = torch.tensor(gray("wrist", np.arange(15)), dtype=torch.float32)
        assert (img[:, 0].mean((1, 2, 3)) - expect_top).abs().max() < 4
        assert (img[:, 1].mean((1, 2, 3)) - expect_wrist).abs().max() < 4
        # and the chunk sampler reads it
        b = ChunkDataset(out, chunk_size=4, normalize=False).sample(32)
        assert b[ACTION_CHUNK_KEY].shape == (32, 4, 7) and b[FUTURE_IMAGE_KEY].shape == (32, 2, 3, 32, 32)
        fut_level = b[FUTURE_IMAGE_KEY][:, 0].float().mean((1, 2, 3))
        last = torch.tensor([5 if i < 6 else 14 for i in b[INDEX_KEY].tolist()])
        fut_row = torch.minimum(b[INDEX_KEY] + 4, last)
        assert ((fut_level - (10 + 7 * fut_row.float())).abs() < 4).all()

    def test_errors(self, tmp_path, version):
        root = tmp_path / "lerobot"
        (write_v21 if version == "v2.1" else write_v30)(root)
        with pytest.raises(KeyError, match="not a feature"):
            LeRobotLocalReader(root, state_key="observation.joints")
        with pytest.raises(KeyError, match="camera features"):
            LeRobotLocalReader(root, camera_keys=["observation.images.side"])
        with pytest.raises(ValueError, match="different sizes"):
            convert_lerobot(root, tmp_path / "ds")  # 64 px and 48 px views without image_size
        assert not (tmp_path / "ds").exists()
        with pytest.raises(FileNotFoundError, match="not a LeRobot dataset"):
            LeRobotLocalReader(tmp_path)


def test_v21_image_features_in_parquet(tmp_path):
    """LeRobot ``image`` features (PNG bytes inside the parquet) instead of videos."""
    from PIL import Image
    import io

    root = tmp_path / "lerobot"
    rng = np.random.default_rng(0)
    cols = frame_table(rng, 0, 0, 5)
    pngs = []
    for i in range(5):
        buf = io.BytesIO()
        Image.fromarray(np.full((20, 20, 3), 30 * i, dtype=np.uint8)).save(buf, format="PNG")
        pngs.append({"bytes": buf.getvalue(), "path": f"frame_{i:06d}.png"})
    table = to_arrow(cols).append_column("observation.image", pa.array(pngs))
    (root / "data/chunk-000").mkdir(parents=True)
    pq.write_table(table, root / "data/chunk-000/episode_000000.parquet")
    feats = {k: v for k, v in features().items() if not k.startswith("observation.images")}
    feats["observation.image"] = {"dtype": "image", "shape": [20, 20, 3], "names": ["height", "width", "channels"]}
    (root / "meta").mkdir()
    info = {"codebase_version": "v2.1", "fps": FPS, "chunks_size": 1000, "features": feats,
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet", "video_path": None}
    (root / "meta/info.json").write_text(json.dumps(info))
    (root / "meta/episodes.jsonl").write_text(json.dumps({"episode_index": 0, "tasks": [TASKS[0]], "length": 5}))
    (root / "meta/tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": TASKS[0]}))
    ds = EdarDataset(convert_lerobot(root, tmp_path / "ds", image_size=10))
    assert ds.meta.views == ["image"] and ds.frames[IMAGE_KEY].shape == (5, 1, 3, 10, 10)
    assert ds.frames[IMAGE_KEY][:, 0, 0, 5, 5].tolist() == [0, 30, 60, 90, 120]
