"""The README's LIBERO quick path through ``edar-rl`` on a real LIBERO recording.

convert -> train-edar -> train-policy -> evaluate benchmark=libero, each through :func:`edar_rl.cli.main`
with ``+paper=libero`` and tiny sizes, on demonstrations recorded here from LIBERO's simulator in
the layout of its ``scripts/create_dataset.py`` (LIBERO's own demonstrations cannot be downloaded
on these machines; the actions are smooth random ones, not a human's).
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from _quick_path import cli, smooth_actions, train_tiny_paper_agent

pytestmark = [
    pytest.mark.libero,
    pytest.mark.slow,
    pytest.mark.skipif(importlib.util.find_spec("libero") is None, reason="needs LIBERO (the libero extra)"),
]

SUITE, TASK_ID = "libero_spatial", 0


def record_libero_demos(out_dir: str | Path, *, demos: int = 2, steps: int = 12, size: int = 64,
                        suite: str = SUITE, task_id: int = TASK_ID, seed: int = 0) -> Path:
    """Record ``demos`` episodes of ``steps`` steps as LIBERO's create_dataset.py writes them.

    Demo ``i`` starts from the task's initial state ``i``; obs[t] is recorded after action t,
    states[t] before it. Returns ``out_dir/<task name>_demo.hdf5``.
    """
    import h5py
    import robosuite.utils.transform_utils as T
    from libero.libero import benchmark, get_libero_path
    from libero.libero.envs import OffScreenRenderEnv

    from edar_rl.envs.libs.libero import _ensure_libero_config

    _ensure_libero_config()
    bench = benchmark.get_benchmark_dict()[suite]()
    task = bench.get_task(task_id)
    init_states = bench.get_task_init_states(task_id)
    bddl = f"{get_libero_path('bddl_files')}/{task.problem_folder}/{task.bddl_file}"
    env = OffScreenRenderEnv(bddl_file_name=bddl, camera_heights=size, camera_widths=size,
                             camera_names=["robot0_eye_in_hand", "agentview"])
    rng = np.random.default_rng(seed)
    path = Path(out_dir) / f"{task.name}_demo.hdf5"
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        env.seed(seed)
        with h5py.File(path, "w") as f:
            data = f.create_group("data")
            data.attrs["problem_info"] = json.dumps({"problem_name": task.problem, "domain_name": task.problem,
                                                     "language_instruction": task.language})
            data.attrs["bddl_file_name"] = bddl
            data.attrs["macros_image_convention"] = "opengl"
            for i in range(demos):
                env.reset()
                env.set_init_state(init_states[i % len(init_states)])
                actions = smooth_actions(rng, steps)
                states, obs_rec = [], {k: [] for k in ("agentview_rgb", "eye_in_hand_rgb", "ee_states",
                                                      "gripper_states", "joint_states")}
                for action in actions:
                    states.append(env.sim.get_state().flatten())
                    obs, _, _, _ = env.step(action)
                    obs_rec["agentview_rgb"].append(obs["agentview_image"])
                    obs_rec["eye_in_hand_rgb"].append(obs["robot0_eye_in_hand_image"])
                    obs_rec["ee_states"].append(np.hstack([obs["robot0_eef_pos"],
                                                           T.quat2axisangle(obs["robot0_eef_quat"])]))
                    obs_rec["gripper_states"].append(obs["robot0_gripper_qpos"])
                    obs_rec["joint_states"].append(obs["robot0_joint_pos"])
                demo = data.create_group(f"demo_{i}")
                demo.create_dataset("actions", data=actions)
                demo.create_dataset("states", data=np.stack(states))
                dones = np.zeros(steps, np.uint8)
                dones[-1] = 1
                demo.create_dataset("dones", data=dones)
                demo.create_dataset("rewards", data=np.zeros(steps, np.uint8))
                for key, value in obs_rec.items():
                    demo.create_dataset(f"obs/{key}", data=np.stack(value))
    finally:
        env.close()
    return path


def test_quick_path_from_a_recording_to_a_score(tmp_path):
    from libero.libero import benchmark

    from edar_rl.data.format import EdarDataset
    from edar_rl.keys import IMAGE_KEY

    demos, steps, size, horizon = 2, 12, 64, 16
    task = benchmark.get_benchmark_dict()[SUITE]().get_task(TASK_ID)
    record_libero_demos(tmp_path / "hdf5", demos=demos, steps=steps, size=size)
    data, edar, pol, ev = (tmp_path / name for name in ("data", "edar", "policy", "eval"))

    cli("convert", f"src={tmp_path / 'hdf5'}", f"out_dir={data}")
    ds = EdarDataset(data)
    assert ds.meta.source == "libero" and ds.meta.views == ["agentview", "robot0_eye_in_hand"]
    assert ds.meta.tasks == [task.name] and ds.meta.instructions == [task.language]
    # realigned: the first action of each demonstration has no observation before it
    assert [e.length for e in ds.meta.episodes] == [steps - 1] * demos and ds.meta.image_size == [size, size]
    assert tuple(ds.episode(0)[IMAGE_KEY].shape) == (steps - 1, 2, 3, size, size)

    train_tiny_paper_agent("libero", data, edar, pol, views=ds.meta.views, size=size)

    cli("evaluate", "benchmark=libero", f"agent_dir={pol}/agent", f"out_dir={ev}", f"libero.suites=[{SUITE}]",
        f"libero.task_ids=[{TASK_ID}]", "libero.num_init_states=2", f"libero.max_episode_steps={horizon}",
        "num_workers=1", "progress=false")
    results = json.loads((ev / "results.json").read_text())
    name = f"{SUITE}/{TASK_ID}"
    assert list(results["per_task"]) == [name] and results["num_episodes"] == 2 and results["errors"] == 0
    rate = results["per_task"][name]["success_rate"]
    assert results["per_task"][name]["episodes"] == 2 and 0.0 <= rate <= 1.0 and results["per_suite"] == {SUITE: rate}
    episodes = [json.loads(line) for line in (ev / "episodes.jsonl").read_text().splitlines()]
    assert sorted(e["episode_index"] for e in episodes) == [0, 1]
    # truncated at the horizon (a success may end an episode sooner)
    assert all((e["env_steps"] == horizon or e["success"]) and "error" not in e for e in episodes), episodes
    assert "| Spatial | Avg. |" in (ev / "results.md").read_text()
