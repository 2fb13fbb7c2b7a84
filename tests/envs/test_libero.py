"""Tests of the LIBERO env: protocol constants and state conversion always; the simulator where it installs."""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest
import torch
import yaml

from edar_rl.envs.libs.libero import (
    LIBERO_INSTALL,
    LIBERO_MAX_STEPS,
    LIBERO_NUM_INIT_STATES,
    LIBERO_SETTLE_STEPS,
    LIBERO_SUITES,
    LiberoEnv,
    quat_to_axis_angle,
    refresh_libero_config,
)
from edar_rl.keys import EPISODE_INDEX_KEY, IMAGE_KEY, INSTRUCTION_KEY, SIM_STATE_KEY, STATE_KEY, SUCCESS_KEY

_has_libero = importlib.util.find_spec("libero") is not None


class TestProtocol:
    def test_constants(self):
        assert LIBERO_SUITES == ("libero_spatial", "libero_object", "libero_goal", "libero_10")
        # OpenVLA run_libero_eval.py step limits
        assert [LIBERO_MAX_STEPS[s] for s in LIBERO_SUITES] == [220, 280, 300, 520]
        assert LIBERO_MAX_STEPS["libero_90"] == 400
        assert LIBERO_NUM_INIT_STATES == 50 and LIBERO_SETTLE_STEPS == 10

    def test_quat_to_axis_angle(self):
        # a rotation of 90 degrees about z: (x, y, z, w) = (0, 0, sin 45, cos 45)
        q = np.array([0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)])
        np.testing.assert_allclose(quat_to_axis_angle(q), [0.0, 0.0, np.pi / 2], atol=1e-12)
        np.testing.assert_allclose(quat_to_axis_angle(np.array([0.0, 0.0, 0.0, 1.0])), np.zeros(3))
        # against scipy's rotation vector on random unit quaternions
        from scipy.spatial.transform import Rotation

        rng = np.random.default_rng(0)
        for _ in range(5):
            quat = rng.normal(size=4)
            quat /= np.linalg.norm(quat)
            quat *= np.sign(quat[3])  # w >= 0: angle in [0, pi], like scipy
            np.testing.assert_allclose(quat_to_axis_angle(quat), Rotation.from_quat(quat).as_rotvec(), atol=1e-9)


@pytest.mark.skipif(_has_libero, reason="LIBERO is installed")
def test_missing_libero_gives_install_line():
    with pytest.raises(ImportError, match=r"numpy<2.*pip install \"torch==2\.13\.0\" -e \"\.\[libero\]\""):
        LiberoEnv("libero_spatial", 0)
    # the package is not on the registry: an editable install from the checkout, torch pinned beside it
    assert "mujoco==3.3.7" in LIBERO_INSTALL and "edar-rl[" not in LIBERO_INSTALL


class TestConfigRefresh:
    """LIBERO's config file lives in the user's home and outlives the venv that wrote it."""

    def _defaults(self, root):
        paths = {k: root / k for k in ("benchmark_root", "bddl_files", "init_states", "assets")}
        for path in paths.values():
            path.mkdir(parents=True)
        return {**{k: str(v) for k, v in paths.items()}, "datasets": str(root / "datasets")}  # not downloaded

    def test_missing_file_is_written(self, tmp_path):
        defaults = self._defaults(tmp_path / "venv")
        target = tmp_path / "home" / "config.yaml"
        assert refresh_libero_config(target, defaults) == list(defaults)
        assert yaml.safe_load(target.read_text()) == defaults
        assert refresh_libero_config(target, defaults) == []  # valid now, left alone

    def test_stale_paths_of_a_removed_venv_are_refreshed(self, tmp_path):
        defaults = self._defaults(tmp_path / "new-venv")
        custom = tmp_path / "my_datasets"
        custom.mkdir()
        old = {k: str(tmp_path / "removed-venv" / k) for k in defaults} | {"datasets": str(custom)}
        target = tmp_path / "config.yaml"
        target.write_text(yaml.safe_dump(old))
        refreshed = refresh_libero_config(target, defaults)
        assert refreshed == ["benchmark_root", "bddl_files", "init_states", "assets"]
        # stale entries take this installation's paths; the existing custom folder is kept
        assert yaml.safe_load(target.read_text()) == defaults | {"datasets": str(custom)}

    @pytest.mark.libero
    @pytest.mark.skipif(not _has_libero, reason=f"needs LIBERO: {LIBERO_INSTALL}")
    def test_real_libero_reads_the_refreshed_file(self, tmp_path, monkeypatch):
        from libero.libero import get_default_path_dict, get_libero_path

        from edar_rl.envs.libs.libero import _ensure_libero_config

        stale = {k: str(tmp_path / "gone" / k) for k in get_default_path_dict()}
        (tmp_path / "config.yaml").write_text(yaml.safe_dump(stale))
        monkeypatch.setenv("LIBERO_CONFIG_PATH", str(tmp_path))
        assert get_libero_path("init_states") == stale["init_states"]  # what failed before
        _ensure_libero_config()
        assert get_libero_path("init_states") == get_default_path_dict()["init_states"]
        assert Path(get_libero_path("bddl_files")).is_dir()


@pytest.mark.libero
@pytest.mark.slow
@pytest.mark.skipif(not _has_libero, reason=f"needs LIBERO: {LIBERO_INSTALL}")
class TestRealLibero:
    def test_layout_protocol_and_specs(self):
        from torchrl.envs.utils import check_env_specs

        from edar_rl.envs.cameras import LIBERO_CAMERAS

        # a view name that is no camera is refused before the simulator is built (robosuite would fail in reset)
        with pytest.raises(ValueError, match=r"\['image2'\] are not LIBERO cameras"):
            LiberoEnv("libero_spatial", 0, camera_names=("agentview", "image2"))
        env = LiberoEnv("libero_spatial", 0, image_size=64, episode_index=3)
        try:
            model = env._env.env.sim.model
            cameras = {model.camera_id2name(i) for i in range(model.ncam)}
            assert cameras <= set(LIBERO_CAMERAS) and {"agentview", "robot0_eye_in_hand"} <= cameras
            check_env_specs(env)
            assert env.max_episode_steps == 220 and env.settle_steps == 10
            env.set_episode_index(3)
            td = env.reset()
            assert td[IMAGE_KEY].shape == (2, 3, 64, 64) and td[IMAGE_KEY].dtype == torch.uint8
            assert td[STATE_KEY].shape == (8,)
            assert td[SIM_STATE_KEY].ndim == 1 and td[SIM_STATE_KEY].shape[0] > 8
            assert td[EPISODE_INDEX_KEY].item() == 3 and env._current_init_state_index == 3
            assert isinstance(td[INSTRUCTION_KEY], str) and td[INSTRUCTION_KEY]
            assert env.action_spec.shape == (7,)
            # episode 53 uses initial state 3 again, reached directly
            env.set_episode_index(53)
            again = env.reset()
            assert env._current_init_state_index == 3
            torch.testing.assert_close(again[SIM_STATE_KEY], td[SIM_STATE_KEY])
            nxt = env.rand_step(td)["next"]
            assert nxt[SUCCESS_KEY].dtype == torch.bool
            assert nxt[IMAGE_KEY].float().std() > 0
            # the run-time switch: zeros while off, on-demand frames still available
            env.set_render_images(False)
            nxt = env.rand_step(nxt)["next"]
            assert not nxt[IMAGE_KEY].any() and env.render_views().any()
            env.set_render_images(True)
            assert env.rand_step(nxt)["next"][IMAGE_KEY].any()
        finally:
            env.close()

    def test_an_episode_is_a_function_of_its_initial_state(self):
        # LIBERO places the fixtures (here a cabinet and a stove) from NumPy's global RNG at every reset, and
        # the initial states do not hold them: episodes depended on what drew from that RNG before them
        actions = np.random.default_rng(0).uniform(-0.6, 0.6, size=(12, 7)).astype(np.float32)

        def episode(env, index):
            env.set_episode_index(index)
            td = env.reset()
            model = env.robosuite_env.sim.model
            fixtures = np.concatenate([model.body_pos.ravel(), model.body_quat.ravel()])
            states = []
            for action in actions:
                td = env.step(td.set("action", torch.from_numpy(action)))["next"]
                states.append(np.asarray(env.robosuite_env.sim.get_state().flatten()))
            return fixtures, np.stack(states)

        def global_rng():  # the whole state: the key, the position in it and the cached Gaussian
            _, key, pos, has_gauss, gauss = np.random.get_state()
            return key.tobytes(), pos, has_gauss, gauss

        np.random.seed(7)
        built_from = global_rng()
        env = LiberoEnv("libero_spatial", 6, camera_names=("agentview",), image_size=32)
        assert global_rng() == built_from  # building it draws nothing either
        try:
            first = episode(env, 1)
            episode(env, 0)
            np.random.seed(999)
            before = global_rng()
            again = episode(env, 1)
            # the caller's global RNG is where it was: a reset no longer draws from it
            assert global_rng() == before
        finally:
            env.close()
        np.testing.assert_array_equal(again[0], first[0])
        np.testing.assert_array_equal(again[1], first[1])
        # LIBERO's own behaviour, kept as an option: the fixtures move with the global RNG
        env = LiberoEnv("libero_spatial", 6, camera_names=("agentview",), image_size=32,
                        fixture_placement="global_rng")
        try:
            np.random.seed(0)
            fixtures_0 = episode(env, 1)[0]
            np.random.seed(1)
            fixtures_1 = episode(env, 1)[0]
        finally:
            env.close()
        assert not np.array_equal(fixtures_0, fixtures_1)
        with pytest.raises(ValueError, match="fixture_placement='per_process' is not one we know"):
            LiberoEnv("libero_spatial", 6, fixture_placement="per_process")

    def test_latent_transform_and_visual_tokens(self):
        from torchrl.envs import TransformedEnv
        from torchrl.envs.utils import check_env_specs

        from edar_rl.envs.transforms import LatentActionTransform
        from edar_rl.keys import EXECUTED_STEPS_KEY, LATENT_KEY, VISUAL_TOKENS_KEY
        from edar_rl.modules import EDAR, EDARConfig
        from edar_rl.normalization import NormalizationStats
        from edar_rl.vision import VisualTokens, make_image_encoder

        torch.manual_seed(0)
        stats = NormalizationStats.from_data(action=torch.rand(64, 7) * 0.2 - 0.1)
        cfg = EDARConfig.from_preset("cpu_tiny", action_dim=7, chunk_size=8, context_dim=8, num_context_tokens=2)
        edar = EDAR(cfg, metadata={"normalization": stats.to_dict()})
        env = TransformedEnv(LiberoEnv("libero_spatial", 0, image_size=64), LatentActionTransform(edar, n_exec=4))
        env = env.append_transform(VisualTokens(make_image_encoder("offline")))
        try:
            check_env_specs(env)
            assert LATENT_KEY in env.full_action_spec.keys(True, True)
            rollout = env.rollout(2)  # random latents, decoded into 4 LIBERO steps each
            assert rollout.get(("next", *EXECUTED_STEPS_KEY)).squeeze(-1).tolist() == [4, 4]
            tokens = rollout.get(("next", *VISUAL_TOKENS_KEY))
            assert tokens.shape[0] == 2 and tokens.isfinite().all() and tokens.std() > 0
        finally:
            env.close()
