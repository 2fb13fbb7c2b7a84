"""LIBERO's original HDF5 demonstrations (edar_rl.data.libero) on small files written here in LIBERO's layout."""

from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest
import torch

h5py = pytest.importorskip("h5py", reason="h5py comes with the libero and test extras")

from edar_rl.data.chunks import ChunkDataset  # noqa: E402
from edar_rl.data.format import EdarDataset  # noqa: E402
from edar_rl.data.libero import LiberoHDF5Reader, convert_libero_hdf5  # noqa: E402
from edar_rl.keys import ACTION_KEY, IMAGE_KEY, SIM_STATE_KEY, STATE_KEY, SUCCESS_KEY  # noqa: E402

S = 16
LENGTHS = {"demo_0": 6, "demo_1": 4, "demo_10": 5}  # demo_10 sorts after demo_1 as text, not as a number


def upright(marker: int, view: int) -> np.ndarray:
    """An asymmetric ``(S, S, 3)`` image: a ramp, the marker in channel 0, the view in channel 2."""
    img = np.zeros((S, S, 3), np.uint8)
    img[..., 0] = marker
    img[..., 1] = np.arange(S)[:, None] * 8 + np.arange(S)[None, :]  # tells rows and columns apart
    img[..., 2] = view
    return img


def write_libero(path, instruction, offset=0, problem_info=True):
    """A file as LIBERO's create_dataset.py writes it: obs[t] after action t, states[t] before it."""
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        if problem_info:
            data.attrs["problem_info"] = json.dumps({"problem_name": "libero_tabletop_manipulation",
                                                    "language_instruction": instruction})
        data.attrs["macros_image_convention"] = "opengl"
        for name, T in LENGTHS.items():
            base = offset + 100 * int(name.split("_")[1])
            after = base + np.arange(1, T + 1)  # what obs[t] encodes: the step after action t
            demo = data.create_group(name)
            demo.create_dataset("actions", data=np.stack([base + np.arange(T)] * 7, -1).astype(np.float64))
            demo.create_dataset("states", data=np.stack([base + np.arange(T)] * 30, -1).astype(np.float64))
            dones = np.zeros(T, np.uint8)
            dones[-1] = 1
            demo.create_dataset("dones", data=dones)
            obs = demo.create_group("obs")
            obs.create_dataset("ee_states", data=np.stack([after] * 6, -1).astype(np.float64))
            obs.create_dataset("gripper_states", data=np.stack([after] * 2, -1).astype(np.float64))
            obs.create_dataset("joint_states", data=np.zeros((T, 7)))
            for key, view in (("agentview_rgb", 0), ("eye_in_hand_rgb", 1)):
                # stored upside down (robosuite's OpenGL convention)
                obs.create_dataset(key, data=np.stack([upright(int(a) % 256, view)[::-1, ::-1] for a in after]))


@pytest.fixture
def suite(tmp_path):
    folder = tmp_path / "libero_spatial"
    folder.mkdir()
    write_libero(folder / "pick_up_the_bowl_demo.hdf5", "pick up the bowl")
    write_libero(folder / "KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5", "ignored", offset=50, problem_info=False)
    return folder


class TestLiberoHDF5:
    def test_convert_realigns_flips_and_names_views(self, suite, tmp_path):
        out = convert_libero_hdf5(suite, tmp_path / "ds")
        ds = EdarDataset(out)
        m = ds.meta
        assert m.tasks == ["KITCHEN_SCENE3_turn_on_the_stove", "pick_up_the_bowl"]
        assert m.instructions == ["turn on the stove", "pick up the bowl"]  # from the name when problem_info lacks
        assert m.views == ["agentview", "robot0_eye_in_hand"] and m.image_size == [S, S]  # LiberoEnv's cameras
        assert m.source == "libero" and m.fps == 20.0
        # demos in numeric order, one action fewer each (the first has no observation before it)
        assert [e.length for e in m.episodes] == [5, 3, 4] * 2
        assert m.action_dim == 7 and m.state_dim == 8 and m.sim_state_dim == 30
        for e in m.episodes:
            ep = ds.episode(e.index)
            action = ep[ACTION_KEY][:, 0]
            # every entry of a frame belongs to the same instant: before action t
            torch.testing.assert_close(ep[SIM_STATE_KEY][:, 0], action)
            torch.testing.assert_close(ep[STATE_KEY], action[:, None].expand(-1, 8))
            for view in range(2):
                expected = torch.stack([torch.from_numpy(upright(int(a) % 256, view)).permute(2, 0, 1) for a in action])
                assert torch.equal(ep[IMAGE_KEY][:, view], expected)  # upright, as the env renders
            assert ep[SUCCESS_KEY][-1].item() and not ep[SUCCESS_KEY][:-1].any()
        assert ChunkDataset(out, chunk_size=4).sample(8)[IMAGE_KEY].shape == (8, 2, 3, S, S)

    def test_file_pairing_kept_on_request(self, suite):
        reader = LiberoHDF5Reader(suite / "pick_up_the_bowl_demo.hdf5", views=["agentview_rgb"], realign=False)
        frames, task, instruction = next(reader.iter_episodes())
        assert (task, instruction, reader.view_names) == (0, "pick up the bowl", ["agentview"])
        assert frames.shape == (6,) and frames[IMAGE_KEY].shape == (6, 1, 3, S, S)
        torch.testing.assert_close(frames[STATE_KEY][:, 0], frames[ACTION_KEY][:, 0] + 1)  # obs after the action

    def test_errors(self, suite, tmp_path):
        empty = tmp_path / "empty"
        empty.mkdir()
        with pytest.raises(FileNotFoundError, match="no \\*.hdf5 file"):
            LiberoHDF5Reader(empty)
        with pytest.raises(FileNotFoundError, match="does not exist"):
            LiberoHDF5Reader(tmp_path / "nowhere.hdf5")
        with h5py.File(suite / "pick_up_the_bowl_demo.hdf5", "a") as f:
            del f["data/demo_1/obs/eye_in_hand_rgb"]
        with pytest.raises(KeyError, match="demo_1 misses.*eye_in_hand_rgb.*Arrays"):
            convert_libero_hdf5(suite, tmp_path / "bad")
        assert not (tmp_path / "bad").exists()


@pytest.mark.libero
@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("libero") is None, reason="needs LIBERO (the libero extra)")
def test_a_real_recording_converts_to_what_the_env_sees(tmp_path):
    """Record a few steps as LIBERO's create_dataset.py does, convert, and compare with LiberoEnv."""
    import robosuite.utils.transform_utils as T
    from libero.libero import benchmark, get_libero_path
    from libero.libero.envs import OffScreenRenderEnv

    from edar_rl.envs.libs.libero import LiberoEnv, _ensure_libero_config

    _ensure_libero_config()
    suite = benchmark.get_benchmark_dict()["libero_spatial"]()
    task = suite.get_task(0)
    size = 64
    rec = OffScreenRenderEnv(bddl_file_name=f"{get_libero_path('bddl_files')}/{task.problem_folder}/{task.bddl_file}",
                             camera_heights=size, camera_widths=size, camera_names=["robot0_eye_in_hand", "agentview"])
    rec.seed(0)
    rec.reset()
    rec.set_init_state(suite.get_task_init_states(0)[0])
    actions = np.random.default_rng(0).uniform(-1, 1, (5, 7))
    states, recorded = [], {"agentview_rgb": [], "eye_in_hand_rgb": [], "ee_states": [], "gripper_states": []}
    for action in actions:
        states.append(rec.sim.get_state().flatten())
        obs, _, _, _ = rec.step(action)  # obs after the action, as create_dataset.py records it
        recorded["agentview_rgb"].append(obs["agentview_image"])
        recorded["eye_in_hand_rgb"].append(obs["robot0_eye_in_hand_image"])
        recorded["ee_states"].append(np.hstack([obs["robot0_eef_pos"], T.quat2axisangle(obs["robot0_eef_quat"])]))
        recorded["gripper_states"].append(obs["robot0_gripper_qpos"])
    states.append(rec.sim.get_state().flatten())
    rec.close()
    with h5py.File(tmp_path / "task_demo.hdf5", "w") as f:
        demo = f.create_group("data/demo_0")
        demo.create_dataset("actions", data=actions)
        demo.create_dataset("states", data=np.stack(states[:-1]))
        for key, value in recorded.items():
            demo.create_dataset(f"obs/{key}", data=np.stack(value))
    data = EdarDataset(convert_libero_hdf5(tmp_path / "task_demo.hdf5", tmp_path / "ds"))
    frames = data.episode(0)
    assert frames.shape == (4,) and data.meta.views == ["agentview", "robot0_eye_in_hand"]
    env = LiberoEnv("libero_spatial", 0, image_size=size, render_quality="default")  # robosuite's own settings
    try:
        env.reset()
        sim = env._env.env.sim
        renders, proprio = [], []
        for state in states:
            sim.set_state_from_flattened(state)
            sim.forward()
            renders.append(env.render_views().float())
            proprio.append(env._state8(env._env.env._get_observations(force_update=True)))
    finally:
        env.close()
    for k in range(4):
        # frame k is the observation before action k + 1: the scene at states[k + 1], upright. The
        # recorder's observables lag the state by a physics substep: ~5 of 255 apart, neighbours >= 9
        diffs = [float((r - frames[IMAGE_KEY][k].float()).abs().mean()) for r in renders]
        assert int(np.argmin(diffs)) == k + 1 and diffs[k + 1] < 8, diffs
        # LiberoEnv's 8-d state (the same substep lag: ~0.01 apart, neighbours farther)
        gaps = [float((p - frames[STATE_KEY][k]).abs().max()) for p in proprio]
        assert int(np.argmin(gaps)) == k + 1 and gaps[k + 1] < 0.02, gaps
        torch.testing.assert_close(frames[SIM_STATE_KEY][k], torch.as_tensor(states[k + 1], dtype=torch.float32))
        torch.testing.assert_close(frames[ACTION_KEY][k], torch.as_tensor(actions[k + 1], dtype=torch.float32))
