"""The README's CALVIN quick path through ``edar-rl`` on a real CALVIN recording.

convert -> train-edar -> train-policy -> evaluate benchmark=calvin, each through :func:`edar_rl.cli.main`
with ``+paper=calvin`` and tiny sizes, on a split recorded here from CALVIN's simulator in the layout
of its datasets (``episode_XXXXXXX.npz`` frames, ``ep_start_end_ids.npy``, ``lang_annotations/`` and
the ``validation/.hydra/merged_config.yaml`` the evaluation builds its env from). CALVIN's datasets
cannot be downloaded on these machines; the actions are smooth random ones, not a teleoperator's, and
the language windows are labels, not what the robot did.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from _quick_path import cli, smooth_actions, train_tiny_paper_agent

pytestmark = [
    pytest.mark.calvin,
    pytest.mark.slow,
    pytest.mark.skipif(importlib.util.find_spec("calvin_env") is None, reason="needs calvin_env (README)"),
]

FIRST = 360575  # CALVIN frame ids are global, not 0-based
SUBTASKS = ["open_drawer", "move_slider_left"]


def record_calvin_split(root: str | Path, *, steps: int = 48, window: int = 32, seed: int = 0) -> Path:
    """Record one play episode of ``steps`` frames as a CALVIN dataset ``root`` (``training/``, ``validation/``).

    The env config is calvin_env's ``config_data_collection`` (static, gripper and tactile cameras),
    saved as ``validation/.hydra/merged_config.yaml`` as CALVIN's datasets ship it. Frame ``t`` holds
    the observation before action ``t`` (static 200 px, gripper 84 px, rendered at the cameras' own
    sizes), ``rel_actions`` the action sent and ``actions`` the tcp pose it reached. Two language
    windows of ``window`` frames, overlapping as CALVIN's do, are labelled :data:`SUBTASKS`.
    Returns ``root``.
    """
    import calvin_env
    from omegaconf import OmegaConf

    from edar_rl.envs.libs.calvin import CALVIN_INSTRUCTIONS, CalvinEnv, _compose_calvin_config

    root = Path(root)
    hydra_dir = root / "validation" / ".hydra"
    hydra_dir.mkdir(parents=True)
    conf_dir = Path(next(iter(calvin_env.__path__))).parent / "conf"
    config = _compose_calvin_config(conf_dir, ["cameras=static_gripper_tactile"])
    OmegaConf.save(config, hydra_dir / "merged_config.yaml")
    split = root / "training"
    split.mkdir()
    env = CalvinEnv(None, env_config=hydra_dir / "merged_config.yaml", seed=seed)
    sim = env._env  # the simulator itself: its get_obs renders every camera at its own size
    try:
        obs = sim.reset()
        for t, action in enumerate(smooth_actions(np.random.default_rng(seed), steps)):
            nxt, _, _, _ = sim.step(action)
            np.savez(
                split / f"episode_{FIRST + t:07d}.npz",
                rgb_static=obs["rgb_obs"]["rgb_static"], rgb_gripper=obs["rgb_obs"]["rgb_gripper"],
                depth_static=obs["depth_obs"]["depth_static"], depth_gripper=obs["depth_obs"]["depth_gripper"],
                robot_obs=obs["robot_obs"], scene_obs=obs["scene_obs"], rel_actions=action,
                actions=np.concatenate([nxt["robot_obs"][:6], action[6:]]),
            )
            obs = nxt
    finally:
        env.close()
    last = FIRST + steps - 1
    np.save(split / "ep_start_end_ids.npy", np.array([[FIRST, last]]))
    windows = [(FIRST, FIRST + window - 1), (last - window + 1, last)]
    ann = {
        "info": {"episodes": [], "indx": [tuple(np.int64(x) for x in w) for w in windows]},
        "language": {"ann": [CALVIN_INSTRUCTIONS[s] for s in SUBTASKS], "task": list(SUBTASKS),
                     "emb": np.zeros((len(SUBTASKS), 1, 384), dtype=np.float32)},
    }
    (split / "lang_annotations").mkdir()
    np.save(split / "lang_annotations" / "auto_lang_ann.npy", ann, allow_pickle=True)
    return root


def test_quick_path_from_a_recording_to_a_score(tmp_path):
    import torch

    from edar_rl.data.format import EdarDataset
    from edar_rl.envs.libs.calvin import CALVIN_INSTRUCTIONS, CALVIN_MAX_SUBTASK_STEPS
    from edar_rl.eval.calvin import calvin_chain_specs
    from edar_rl.keys import ACTION_KEY, IMAGE_KEY, SIM_STATE_KEY

    steps, window, size = 48, 32, 64
    root = record_calvin_split(tmp_path / "task_D_D", steps=steps, window=window)
    data, edar, pol, ev = (tmp_path / name for name in ("data", "edar", "policy", "eval"))

    cli("convert", f"src={root}", f"out_dir={data}", f"image_size={size}")  # the dataset root: its training/ split
    ds = EdarDataset(data)
    assert ds.meta.source == "calvin" and ds.meta.views == ["static", "gripper"] and ds.meta.image_size == [size, size]
    assert ds.meta.tasks == SUBTASKS and ds.meta.instructions == [CALVIN_INSTRUCTIONS[s] for s in SUBTASKS]
    assert [e.length for e in ds.meta.episodes] == [window, window]  # the language windows, not the play episode
    ep1 = ds.episode(1)
    assert tuple(ep1[IMAGE_KEY].shape) == (window, 2, 3, size, size) and ep1[IMAGE_KEY].float().std() > 0
    # the second window's frames are the recording's last ones: its rel_actions and its robot ++ scene state
    last = np.load(root / "training" / f"episode_{FIRST + steps - 1:07d}.npz")
    torch.testing.assert_close(ep1[ACTION_KEY][-1].double(), torch.from_numpy(last["rel_actions"]), atol=1e-6, rtol=0)
    torch.testing.assert_close(ep1[SIM_STATE_KEY][-1].double(),
                               torch.from_numpy(np.concatenate([last["robot_obs"], last["scene_obs"]])),
                               atol=1e-4, rtol=1e-6)

    train_tiny_paper_agent("calvin", data, edar, pol, views=ds.meta.views, size=size)

    # the evaluation's env from the dataset's merged_config.yaml; the protocol's 360 steps per subtask
    # (evaluate has no shorter limit for CALVIN)
    cli("evaluate", "benchmark=calvin", f"agent_dir={pol}/agent", f"out_dir={ev}", f"calvin.dataset_dir={root}",
        "calvin.num_chains=1", "num_workers=1", "progress=false")
    results = json.loads((ev / "results.json").read_text())
    assert results["protocol"]["benchmark"] == "calvin" and results["num_chains"] == 1 and results["errors"] == 0
    (chain,) = results["episodes"]
    assert "error" not in chain and chain["sequence"] == calvin_chain_specs(1)[0].payload["sequence"]
    completed = chain["completed"]
    assert 0 <= completed <= 5 and results["avg_len"] == completed
    assert results["chain_sr"] == {str(k): float(completed >= k) for k in range(1, 6)}
    # the chain stops at its first failure; a failed subtask ran the protocol's 360 simulator steps
    attempts = chain["subtasks"]
    assert [s["subtask"] for s in attempts] == chain["sequence"][: len(attempts)]
    assert [s["success"] for s in attempts] == [True] * completed + [False] * (len(attempts) - completed)
    assert all(s["env_steps"] == CALVIN_MAX_SUBTASK_STEPS for s in attempts if not s["success"]), attempts
    assert chain["env_steps"] == sum(s["env_steps"] for s in attempts)
    assert f"| {100.0 * (completed >= 1):.1f} |" in (ev / "results.md").read_text()
    assert f"| {float(completed):.2f} |" in (ev / "results.md").read_text()
