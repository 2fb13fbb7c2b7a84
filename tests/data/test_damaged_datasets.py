"""Every kind of damage to a LeRobot, LIBERO or CALVIN dataset is one line of ``edar-rl convert``, exit status 2.

One case per kind of damage: each writes a small dataset in the format's exact layout, damages
one file the way a broken download or copy does, and runs ``edar-rl convert`` on it through
:func:`edar_rl.cli.main`. The line must name the file (or the entry) and say what to do; no
traceback, nothing written under ``out_dir``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")

from _hf_libero import write_hf_libero  # noqa: E402
from test_calvin import FIRST, write_calvin  # noqa: E402

from edar_rl import cli  # noqa: E402


def convert_error(capsys, tmp_path: Path, src: Path, *options: str) -> str:
    """Runs ``edar-rl convert src=<src>``; returns its one error line (after checking there is exactly one)."""
    out = tmp_path / "converted"
    rc = cli.main(["convert", f"src={src}", f"out_dir={out}", *options])
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith("edar-rl convert: error: ")]
    assert rc == 2 and len(lines) == 1 and "Traceback" not in err, err
    assert " — " in lines[0] and not out.exists(), lines[0]
    return lines[0]


def check_damage(capsys, tmp_path: Path, src: Path, write, damage, says: str, *options: str) -> None:
    """``write(src)``, ``damage(src)``, then ``edar-rl convert``: one line that says ``says``."""
    write(src)
    damage(src)
    line = convert_error(capsys, tmp_path, src.parent if src.suffix == ".hdf5" else src, *options)
    assert says in line, line


def garble(path: Path, keep: int = 0) -> None:
    """A truncated (``keep`` > 0) or overwritten file."""
    data = path.read_bytes()
    path.write_bytes(data[:keep] if keep else b"\x00garbage\xff" * 8)


def rewrite_parquet(path: Path, edit) -> None:
    pq.write_table(edit(pq.read_table(path)), path)


# -- LeRobot: the HuggingFace LIBERO layout (images in the parquet files) ----------------------------------
V3, V21 = "data/chunk-000/file-000.parquet", "data/chunk-000/episode_000000.parquet"


def _info(root: Path, edit) -> None:
    info = json.loads((root / "meta/info.json").read_text())
    edit(info)
    (root / "meta/info.json").write_text(json.dumps(info))


def _png_garbage(table):
    cells = table.column("observation.images.image").to_pylist()
    cells[3] = {"bytes": b"\x89PNG broken", "path": None}
    return table.set_column(0, "observation.images.image", pa.array(cells))


def _ragged_state(table):
    rows = table.column("observation.state").to_pylist()
    rows[2] = rows[2][:5]
    i = table.column_names.index("observation.state")
    return table.set_column(i, "observation.state", pa.array(rows, type=pa.list_(pa.float32())))


LEROBOT_DAMAGE = {
    # name: (version, damage(root), what the line says)
    "info.json is not JSON": ("v3.0", lambda r: (r / "meta/info.json").write_text('{"fps": 10,'),
                              "LeRobot metadata file"),
    "info.json is a list": ("v3.0", lambda r: (r / "meta/info.json").write_text("[1, 2]"), "holds a JSON list"),
    "no codebase_version": ("v3.0", lambda r: _info(r, lambda i: i.pop("codebase_version")), "no codebase_version"),
    "codebase v1.6": ("v3.0", lambda r: _info(r, lambda i: i.update(codebase_version="v1.6")), "is not supported"),
    "no fps": ("v3.0", lambda r: _info(r, lambda i: i.pop("fps")), "no number under 'fps'"),
    "no features": ("v3.0", lambda r: _info(r, lambda i: i.update(features=[])), "no 'features' table"),
    "no state feature": ("v3.0", lambda r: _info(r, lambda i: i["features"].pop("observation.state")),
                         "state_key='observation.state' is not a feature"),
    "tasks.parquet missing": ("v3.0", lambda r: (r / "meta/tasks.parquet").unlink(), "no meta/tasks.parquet"),
    "tasks.parquet garbled": ("v3.0", lambda r: garble(r / "meta/tasks.parquet"), "tasks.parquet is damaged"),
    "tasks.jsonl bad line": ("v2.1", lambda r: (r / "meta/tasks.jsonl").write_text('{"task_index": 0,\n'),
                             "tasks.jsonl is damaged"),
    "tasks.jsonl row without task": ("v2.1", lambda r: (r / "meta/tasks.jsonl").write_text('{"task_index": 0}\n'),
                                     "has a row without ['task_index', 'task']"),
    "episodes missing": ("v2.1", lambda r: (r / "meta/episodes.jsonl").unlink(), "no meta/episodes/"),
    "episodes parquet truncated": ("v3.0", lambda r: garble(r / "meta/episodes/chunk-000/file-000.parquet", keep=40),
                                   "file-000.parquet is damaged"),
    "episodes.jsonl row without index": ("v2.1", lambda r: (r / "meta/episodes.jsonl").write_text('{"length": 7}\n'),
                                         "has a row without ['episode_index']"),
    "no data file": ("v3.0", lambda r: (r / V3).unlink(), "no parquet file under"),
    "data parquet garbled": ("v2.1", lambda r: garble(r / V21), "episode_000000.parquet is damaged"),
    "data parquet truncated": ("v3.0", lambda r: garble(r / V3, keep=200), "file-000.parquet is damaged"),
    "column missing": ("v3.0", lambda r: rewrite_parquet(r / V3, lambda t: t.drop_columns(["action"])),
                       "column 'action' is missing"),
    "files of other columns": ("v2.1", lambda r: rewrite_parquet(
        r / V21, lambda t: t.set_column(t.column_names.index("index"), "index", t.column("index").cast(pa.string()))),
        "the parquet files of"),
    "ragged state": ("v3.0", lambda r: rewrite_parquet(r / V3, _ragged_state), "column 'observation.state'"),
    "PNG garbled": ("v3.0", lambda r: rewrite_parquet(r / V3, _png_garbage), "an image in the parquet files of"),
    "episode length": ("v2.1", lambda r: (r / "meta/episodes.jsonl").write_text(
        '{"episode_index": 0, "tasks": ["t"], "length": 9}\n{"episode_index": 1, "tasks": ["t"], "length": 5}\n'),
        "says 9 frames, the parquet files hold 7"),
    "episode without frames": ("v2.1", lambda r: (r / "meta/episodes.jsonl").write_text(
        '{"episode_index": 0, "length": 7}\n{"episode_index": 1, "length": 5}\n{"episode_index": 2, "length": 3}\n'),
        "episode 2 is listed"),
    "task index unknown": ("v2.1", lambda r: (r / "meta/tasks.jsonl").write_text('{"task_index": 0, "task": "t"}\n'),
                           "task_index 1 is not in the tasks"),
}


@pytest.mark.parametrize("kind", list(LEROBOT_DAMAGE))
def test_lerobot_damage(capsys, tmp_path, kind):
    version, damage, says = LEROBOT_DAMAGE[kind]
    check_damage(capsys, tmp_path, tmp_path / "hf", lambda r: write_hf_libero(r, version=version, size=16), damage, says)


# -- LeRobot videos (LeRobot's default storage) ---------------------------------------------------------------
VIDEO = "videos/observation.images.top/chunk-000/file-000.mp4"


def _short_video(root: Path) -> None:
    from test_lerobot import write_mp4

    write_mp4(root / VIDEO, np.arange(4) * 10, 64, "libx264")  # 4 frames for 15 timestamps


VIDEO_DAMAGE = {
    "video missing": (lambda r: (r / VIDEO).unlink(), "is missing: the LeRobot dataset is incomplete"),
    "video garbled": (lambda r: garble(r / VIDEO), "video file"),
    "video truncated to its header": (lambda r: garble(r / VIDEO, keep=64), "video file"),
    "video shorter than its timestamps": (_short_video, "the video does not match the parquet timestamps"),
    "video without its file index": (lambda r: rewrite_parquet(
        r / "meta/episodes/chunk-000/file-000.parquet",
        lambda t: t.drop_columns(["videos/observation.images.top/file_index"])), "lacks"),
    "no video_path": (lambda r: _info(r, lambda i: i.update(video_path=None)), "no 'video_path' template"),
}


@pytest.mark.parametrize("kind", list(VIDEO_DAMAGE))
def test_lerobot_video_damage(capsys, tmp_path, kind):
    pytest.importorskip("av")
    from test_lerobot import write_v30

    check_damage(capsys, tmp_path, tmp_path / "lerobot", write_v30, *VIDEO_DAMAGE[kind], "image_size=16")


# -- LIBERO's HDF5 demonstrations ---------------------------------------------------------------------------------
def _edit_hdf5(path: Path, edit) -> None:
    import h5py

    with h5py.File(path, "a") as f:
        edit(f)


def _resize(f, key, data):
    del f[key]
    f[key] = data


LIBERO_DAMAGE = {
    "not HDF5": (lambda p: garble(p), "HDF5 file"),
    "truncated": (lambda p: garble(p, keep=3000), "is damaged"),
    "no data group": (lambda p: _edit_hdf5(p, lambda f: f.move("data", "other")), "has no 'data' group"),
    "problem_info not JSON": (lambda p: _edit_hdf5(p, lambda f: f["data"].attrs.__setitem__("problem_info", "{oops")),
                              "the problem_info attribute of"),
    "array missing": (lambda p: _edit_hdf5(p, lambda f: f.__delitem__("data/demo_1/obs/gripper_states")),
                      "misses ['obs/gripper_states']"),
    "lengths differ": (lambda p: _edit_hdf5(p, lambda f: _resize(f, "data/demo_0/actions", np.zeros((9, 7)))),
                       "holds arrays of different lengths"),
    "images not RGB": (lambda p: _edit_hdf5(p, lambda f: _resize(f, "data/demo_0/obs/agentview_rgb",
                                                                  np.zeros((6, 16, 16), np.uint8))),
                       "are not [T, H, W, 3] RGB images"),
    "demo not a group": (lambda p: _edit_hdf5(p, lambda f: f["data"].create_dataset("demo_99", data=[1])),
                         "is not a demonstration group"),
}


@pytest.mark.parametrize("kind", list(LIBERO_DAMAGE))
def test_libero_hdf5_damage(capsys, tmp_path, kind):
    pytest.importorskip("h5py")
    from test_libero import write_libero

    (tmp_path / "suite").mkdir()
    check_damage(capsys, tmp_path, tmp_path / "suite" / "pick_up_the_bowl_demo.hdf5",
                 lambda p: write_libero(p, "pick up the bowl"), *LIBERO_DAMAGE[kind], "format=libero")


# -- CALVIN -----------------------------------------------------------------------------------------------------
ANN = "lang_annotations/auto_lang_ann.npy"


class _Evil:
    def __reduce__(self):
        import os

        return (os.system, ("echo pwned",))


def _save_object(path: Path, obj) -> None:
    np.save(path, np.array(obj, dtype=object), allow_pickle=True)


def _frame(root: Path, k: int) -> Path:
    return root / f"episode_{FIRST + k:07d}.npz"


def _rewrite_frame(root: Path, k: int, **changes) -> None:
    with np.load(_frame(root, k)) as z:
        arrays = {name: z[name] for name in z.files}
    arrays.update(changes)
    arrays = {name: a for name, a in arrays.items() if a is not None}
    np.savez(_frame(root, k), **arrays)


CALVIN_DAMAGE = {
    "ids not npy": (lambda r: garble(r / "ep_start_end_ids.npy"), "episode index file"),
    "annotations garbled": (lambda r: garble(r / ANN), "annotation file"),
    "annotations missing": (lambda r: (r / ANN).unlink(), "segments=episodes"),
    "annotations not a dict": (lambda r: _save_object(r / ANN, [1, 2]), "is not a CALVIN annotation dict"),
    "annotations run code": (lambda r: _save_object(r / ANN, [_Evil()]), "Refusing to load global"),
    "annotations misaligned": (lambda r: _save_object(
        r / ANN, {"info": {"indx": [(FIRST + 2, FIRST + 9)]}, "language": {"ann": ["a", "b"], "task": ["t"]}}),
        "they must align"),
    "annotations without windows": (lambda r: _save_object(r / ANN, {"info": {}, "language": {"ann": []}}),
                                    "lacks info.indx"),
    "frame missing": (lambda r: _frame(r, 5).unlink(), "is missing: the CALVIN split is incomplete"),
    "frame garbled": (lambda r: garble(_frame(r, 5)), "frame file"),
    "frame truncated": (lambda r: garble(_frame(r, 5), keep=500), "frame file"),
    "frame without an array": (lambda r: _rewrite_frame(r, 5, rel_actions=None), "misses ['rel_actions']"),
    "frame of another shape": (lambda r: _rewrite_frame(r, 5, robot_obs=np.zeros(9)), "hold 'robot_obs' of shapes"),
}


@pytest.mark.parametrize("kind", list(CALVIN_DAMAGE))
def test_calvin_damage(capsys, tmp_path, kind):
    check_damage(capsys, tmp_path, tmp_path / "training", write_calvin, *CALVIN_DAMAGE[kind], "image_size=16")
    assert "pwned" not in capsys.readouterr().out


# -- the mistakes of issue 31 -------------------------------------------------------------------------------------
class TestConvertMistakes:
    def test_missing_src(self, capsys, tmp_path):
        line = convert_error(capsys, tmp_path, tmp_path / "nowhere")
        assert f"src={tmp_path / 'nowhere'} does not exist" in line
        line = convert_error(capsys, tmp_path, tmp_path / "nowhere", "format=lerobot")
        assert "does not exist" in line

    def test_a_folder_of_another_format(self, capsys, tmp_path):
        (tmp_path / "empty").mkdir()
        assert "is not a LeRobot dataset directory" in convert_error(capsys, tmp_path, tmp_path / "empty", "format=lerobot")
        assert "no format we know" in convert_error(capsys, tmp_path, tmp_path / "empty")

    def test_views_that_are_no_camera(self, capsys, tmp_path):
        write_hf_libero(tmp_path / "hf", size=16)
        line = convert_error(capsys, tmp_path, tmp_path / "hf", "views={image: agentview, image2: wrist}")
        assert "(views.image2=wrist) is not a LIBERO camera" in line
        assert "views.image3 is not a view of" in convert_error(capsys, tmp_path, tmp_path / "hf",
                                                                 "views={image3: agentview}")
        assert "views='image' is neither a list nor a mapping" in convert_error(capsys, tmp_path, tmp_path / "hf",
                                                                                "views=image")

    def test_existing_out_dir(self, capsys, tmp_path):
        write_hf_libero(tmp_path / "hf", size=16)
        (tmp_path / "converted").mkdir()
        rc = cli.main(["convert", f"src={tmp_path / 'hf'}", f"out_dir={tmp_path / 'converted'}"])
        err = capsys.readouterr().err
        assert rc == 2 and "already exists — pass overwrite=true" in err and "Traceback" not in err
