"""The HuggingFace LIBERO dataset's path through ``edar-rl``, in LIBERO's own environment (issue 31).

A dataset in the layout of the LeRobot-format LIBERO dataset the paper trains on (PNG views in the
parquet files, ``observation.images.image`` / ``observation.images.image2``, or ``wrist_image`` in
other ports; v3.0 and v2.1) converts with no renaming by hand, trains, and evaluates on the real
simulator; the mistakes a user makes on that path are one-line errors before any episode.
"""

from __future__ import annotations

import importlib.util
import json
import shutil
import sys
from pathlib import Path

import pytest

from _quick_path import cli, train_tiny_paper_agent

pytestmark = [
    pytest.mark.libero,
    pytest.mark.slow,
    pytest.mark.skipif(importlib.util.find_spec("libero") is None, reason="needs LIBERO (the libero extra)"),
]

sys.path.insert(0, str(Path(__file__).parents[1] / "data"))  # the dataset writer the data tests share
CAMERAS = ["agentview", "robot0_eye_in_hand"]
SUITE = "libero_spatial"


def _rename_views(folder: Path, views: list[str]) -> None:
    # an agent whose views are not the camera names (what a dataset without the mapping gave); the
    # checkpoints hash their weights, not config.json
    def rename(node):
        if isinstance(node, dict):
            return {k: views if k == "camera_names" else rename(v) for k, v in node.items()}
        return [rename(v) for v in node] if isinstance(node, list) else node

    for path in folder.rglob("config.json"):
        path.write_text(json.dumps(rename(json.loads(path.read_text()))))


def test_converts_trains_and_evaluates_with_no_renaming(tmp_path, capsys):
    from _hf_libero import write_hf_libero

    from edar_rl.data.format import EdarDataset
    from edar_rl.keys import ACTION_KEY, IMAGE_KEY

    size = 32
    frames = {}
    for version in ("v3.0", "v2.1"):
        for wrist in ("image2", "wrist_image"):
            src, data = tmp_path / f"hf-{version}-{wrist}", tmp_path / f"data-{version}-{wrist}"
            write_hf_libero(src, version=version, wrist=wrist, size=size)
            cli("convert", f"src={src}", f"out_dir={data}")
            ds = EdarDataset(data)
            assert ds.meta.views == CAMERAS and ds.meta.benchmark == "libero"
            assert ds.meta.view_mapping == {"image": "agentview", wrist: "robot0_eye_in_hand"}
            frames[version, wrist] = ds.frames
    first = frames["v3.0", "image2"]
    for other in frames.values():  # every layout and naming gives the same dataset
        assert (other[IMAGE_KEY] == first[IMAGE_KEY]).all() and (other[ACTION_KEY] == first[ACTION_KEY]).all()

    data, edar, pol, ev = tmp_path / "data-v3.0-image2", tmp_path / "edar", tmp_path / "policy", tmp_path / "eval"
    train_tiny_paper_agent("libero", data, edar, pol, views=CAMERAS, size=size)
    agent_dir = pol / "agent"
    evaluate = ["evaluate", "benchmark=libero", f"agent_dir={agent_dir}", f"libero.suites=[{SUITE}]",
                "libero.task_ids=[0]", "libero.num_init_states=1", "libero.max_episode_steps=8", "num_workers=1",
                "progress=false"]

    # the mistakes of the issue, answered in one line before any episode
    from edar_rl.cli import main

    assert main([*evaluate[:3], "libero.suites=[libero_spacial]", f"out_dir={tmp_path / 'typo'}"]) == 2
    err = capsys.readouterr().err
    assert "edar-rl evaluate: error: unknown LIBERO suite 'libero_spacial'" in err and "did you mean 'libero_spatial'" \
        in err and "Traceback" not in err, err
    bad = tmp_path / "bad_agent"
    shutil.copytree(agent_dir, bad)
    _rename_views(bad, ["image", "image3"])
    assert main(["evaluate", "benchmark=libero", f"agent_dir={bad}", *evaluate[3:], f"out_dir={tmp_path / 'bad'}"]) == 2
    err = capsys.readouterr().err
    assert "view 'image3' of the agent" in err and "is not a LIBERO camera" in err and "Traceback" not in err, err
    assert not (tmp_path / "bad").exists() and not (tmp_path / "typo").exists()

    cli(*evaluate, f"out_dir={ev}")
    results = json.loads((ev / "results.json").read_text())
    assert results["num_episodes"] == 1 and results["errors"] == 0, results
    (episode,) = [json.loads(line) for line in (ev / "episodes.jsonl").read_text().splitlines()]
    assert "error" not in episode and (episode["env_steps"] == 8 or episode["success"]), episode
