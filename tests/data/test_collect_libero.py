"""LIBERO demo collector: task resolution, refusals, seeding, the episode runner and the per-task report on fakes;
a real collection (and one successful expert episode) where LIBERO installs."""

from __future__ import annotations

import importlib.util
import json
from dataclasses import asdict

import numpy as np
import pytest
import torch
from tensordict import TensorDict

import edar_rl.envs.libs.libero_experts as experts_mod
from edar_rl.data.collect import (
    REPORT_NAME,
    _episode_seed,
    collect_shard,
    collect_sharded,
    expert_success_table,
)
from edar_rl.data.collect_libero import (
    LiberoCollectConfig,
    _run_libero_episode,
    check_collectable,
    collect_libero_demos,
    libero_tasks,
)
from edar_rl.data.format import EdarDataset
from edar_rl.keys import ACTION_KEY, IMAGE_KEY, SIM_STATE_KEY, STATE_KEY, SUCCESS_KEY

_has_libero = importlib.util.find_spec("libero") is not None


class TestLiberoTasks:
    def test_names_subsets_and_all(self):
        assert libero_tasks(["libero_object"], [0, 3]) == ["libero_object/0", "libero_object/3"]
        assert libero_tasks(["libero_spatial", "libero_object"], [1]) == ["libero_spatial/1", "libero_object/1"]
        assert len(libero_tasks(["libero_object"])) == 10 and len(libero_tasks("libero_90")) == 90

    def test_refusals(self):
        with pytest.raises(ValueError, match=r"unknown LIBERO suite 'libero_objet' .*did you mean 'libero_object'"):
            libero_tasks(["libero_objet"])
        with pytest.raises(ValueError, match=r"task 10 is out of range for libero_object .*\[0, 9\]"):
            libero_tasks(["libero_object"], [0, 10])
        with pytest.raises(ValueError, match=r"'libero_object/3' is not a task index"):
            libero_tasks(["libero_object"], ["libero_object/3"])
        with pytest.raises(ValueError, match="suites is empty"):
            libero_tasks([])


class TestCheckCollectable:
    def test_a_goal_the_expert_cannot_do_names_the_collectable_tasks(self):
        goals = {f"libero_goal/{i}": [["in", f"obj_{i}", "basket_1_contain_region"]] for i in range(10)}
        goals["libero_goal/0"] = [["open", "wooden_cabinet_1_middle_region"]]
        goals["libero_goal/4"] = [["turnon", "flat_stove_1"]]
        check_collectable(["libero_goal/1", "libero_goal/2"], goals.__getitem__)
        with pytest.raises(ValueError, match=r"libero_goal/0 \('open the drawer'\): goal \['open', .* is not a "
                                             r"pick-and-place — the scripted expert collects tasks "
                                             r"\[1, 2, 3, 5, 6, 7, 8, 9\] of libero_goal: "
                                             r"pass tasks=\[1,2,3,5,6,7,8,9\]"):
            check_collectable(["libero_goal/1", "libero_goal/0"], goals.__getitem__, lambda t: "open the drawer")
        nothing = {f"libero_goal/{i}": [["open", "drawer_1"]] for i in range(10)}
        with pytest.raises(ValueError, match="collects no task of libero_goal: leave it out"):
            check_collectable(["libero_goal/3"], nothing.__getitem__)


@pytest.mark.skipif(_has_libero, reason="LIBERO is installed")
def test_missing_libero_is_one_line_with_the_install_line(tmp_path, capsys):
    from edar_rl.cli import main

    rc = main(["collect", "benchmark=libero", "suites=[libero_object]", "tasks=[0]", f"out_dir={tmp_path / 'd'}"])
    err = capsys.readouterr().err
    (line,) = [ln for ln in err.splitlines() if ln.startswith("edar-rl collect: error: ")]
    assert rc == 2 and "Traceback" not in err
    assert "benchmark=libero needs LIBERO" in line and '-e ".[libero]"' in line and "numpy<2" in line
    # the suite and the task index are checked first, without the simulator
    rc = main(["collect", "benchmark=libero", "suites=[libero_objekt]", f"out_dir={tmp_path / 'd'}"])
    assert rc == 2 and "did you mean 'libero_object'" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_state_options_are_checked_before_the_simulator(tmp_path):
    with pytest.raises(ValueError, match=r"sim_state='flat' is not a LIBERO simulator state — pass privileged"):
        collect_libero_demos(["libero_object"], 1, tmp_path / "d", sim_state="flat")
    with pytest.raises(ValueError, match=r"first_init_state=50 is out of range — pass an initial-state index in \[0, 49\]"):
        collect_libero_demos(["libero_object"], 1, tmp_path / "d", first_init_state=50)
    assert not list(tmp_path.iterdir())


class TestRecipeConfig:
    def test_null_options_take_the_benchmark_defaults(self):
        from edar_rl.cli import compose_config
        from edar_rl.config_validation import check_config
        from edar_rl.recipes.collect import METAWORLD_TASKS, resolve

        cfg = check_config(compose_config("collect"), command="collect")
        mw = resolve(dict(cfg))
        assert (mw["benchmark"], mw["tasks"], mw["image_size"], mw["camera_names"], mw["max_episode_steps"]) == (
            "metaworld", list(METAWORLD_TASKS), 64, ["corner", "corner2"], 500)
        lib_cfg = compose_config("collect", ["benchmark=libero", "tasks=[0,3]"])
        lib = resolve(dict(check_config(lib_cfg, command="collect")))
        assert (lib["tasks"], lib["image_size"], lib["camera_names"], lib["max_episode_steps"], lib["sim_state"]) == (
            [0, 3], 128, ["agentview", "robot0_eye_in_hand"], None, "privileged")
        assert resolve({"benchmark": "libero", "image_size": 32})["image_size"] == 32  # a value set is kept

    def test_refusals(self):
        from edar_rl.cli import compose_config
        from edar_rl.config_validation import check_config
        from edar_rl.recipes.collect import resolve

        with pytest.raises(ValueError, match=r"benchmark='calvin' is not one of \['libero', 'metaworld'\]"):
            resolve({"benchmark": "calvin"})
        with pytest.raises(ValueError, match="goal markers are Meta-World's"):
            resolve({"benchmark": "libero", "goal_marker_size": 0.05})
        with pytest.raises(ValueError, match="sim_state=mujoco with benchmark=metaworld — sim_state is a LIBERO option"):
            resolve({"benchmark": "metaworld", "sim_state": "mujoco"})
        with pytest.raises(ValueError, match="first_init_state=5 with benchmark=metaworld"):
            resolve({"benchmark": "metaworld", "first_init_state": 5})
        with pytest.raises(ValueError, match="render_quality='nice' is not one of"):
            check_config(compose_config("collect", ["render_quality=nice"]), command="collect")
        # null is the benchmark's horizon for collect only; evaluate's stays a positive integer
        with pytest.raises(ValueError, match="max_episode_steps=None is out of range"):
            check_config(compose_config("evaluate", ["max_episode_steps=null"]), command="evaluate")


class FakeLiberoEnv:
    """LiberoEnv's surface the runner uses: the end effector moves by the action; success once it passes x = 1."""

    def __init__(self, max_episode_steps=50):
        self.max_episode_steps = max_episode_steps
        self.calls: list[tuple] = []
        self.robosuite_env = object()
        self.closed = False

    def set_seed(self, seed):
        self.calls.append(("seed", seed))

    def set_episode_index(self, index):
        self.calls.append(("episode", index))
        self.index = index

    def _obs(self, x):
        return TensorDict({STATE_KEY: torch.tensor([x, 0, 0, 0, 0, 0, 0.04, -0.04]),
                           SIM_STATE_KEY: torch.full((5,), float(x)), SUCCESS_KEY: torch.tensor([x >= 1.0]),
                           IMAGE_KEY: torch.zeros(2, 3, 4, 4, dtype=torch.uint8)}, [])

    def reset(self):
        return self._obs(-0.1 * self.index)

    def step(self, td):
        x = float(td[STATE_KEY][0]) + 0.05 * float(td[ACTION_KEY][0])
        td.set("next", self._obs(round(x, 6)))
        return td

    def close(self):
        self.closed = True


class FakeExpert:
    """Always +x, the gripper closed: the translation is perturbed by teleoperation noise, the gripper must stay +1."""

    def __init__(self, env):
        self.env = env

    def __call__(self, eef):
        return np.array([1.0, 0, 0, 0, 0, 0, 1.0])


class TestEpisodeRunner:
    def cfg(self, **kw):
        return LiberoCollectConfig(tasks=["libero_object/3"], episodes_per_task=1, render=False, **kw)

    def test_success_plus_steps_after_and_the_seed(self, monkeypatch):
        monkeypatch.setattr(experts_mod, "LiberoPickPlaceExpert", FakeExpert)
        env, cfg = FakeLiberoEnv(), self.cfg(steps_after_success=3, seed=7)
        frames, success = _run_libero_episode(env, "libero_object/3", 2, cfg)
        # from x = -0.2 at 0.05 per step: the 24th action reaches x = 1, then 3 more steps
        assert success and frames.shape == (27,) and set(frames.keys(True, True)) == {
            STATE_KEY, SIM_STATE_KEY, ACTION_KEY, SUCCESS_KEY}
        succ = frames[SUCCESS_KEY][:, 0]
        assert succ[-3:].all() and not succ[:-3].any()  # frame t: the observation before action t
        # attempt 2 starts from initial state 2, seeded from (seed, suite, task, attempt) only
        assert env.calls == [("seed", _episode_seed(7, "libero_object/3", 2)), ("episode", 2)]
        assert _episode_seed(7, "libero_object/3", 2) != _episode_seed(7, "libero_object/4", 2)
        # first_init_state shifts the initial state, not the seed
        env = FakeLiberoEnv()
        _run_libero_episode(env, "libero_object/3", 2, self.cfg(seed=7, first_init_state=25))
        assert env.calls == [("seed", _episode_seed(7, "libero_object/3", 2)), ("episode", 27)]

    def test_failure_stops_at_the_step_limit(self, monkeypatch):
        monkeypatch.setattr(experts_mod, "LiberoPickPlaceExpert", FakeExpert)
        frames, success = _run_libero_episode(FakeLiberoEnv(max_episode_steps=10), "libero_object/3", 0, self.cfg())
        assert not success and frames.shape == (10,)

    def test_teleop_noise_moves_the_translation_only_and_is_seeded(self, monkeypatch):
        monkeypatch.setattr(experts_mod, "LiberoPickPlaceExpert", FakeExpert)
        cfg = self.cfg(teleop_noise_scale=1.0, steps_after_success=0)
        a, _ = _run_libero_episode(FakeLiberoEnv(), "libero_object/3", 0, cfg)
        b, _ = _run_libero_episode(FakeLiberoEnv(), "libero_object/3", 0, cfg)
        c, _ = _run_libero_episode(FakeLiberoEnv(), "libero_object/3", 1, cfg)
        assert (a == b).all() and not torch.equal(a[ACTION_KEY][:10], c[ACTION_KEY][:10])
        act = a[ACTION_KEY]
        assert (act[:, 6] == 1.0).all() and (act[:, 3:6] == 0).all() and act.abs().max() <= 1.0
        assert not torch.allclose(act[:, :3], torch.tensor([1.0, 0, 0]).expand_as(act[:, :3]))


def _fake_task(task, cfg, shard_dir, progress):
    """A benchmark's collect_task on fakes: attempt a of task k succeeds unless (a + k) % 3 == 0."""
    k = int(task.rsplit("/", 1)[1])

    def run(attempt):
        n = 3 + attempt
        frames = TensorDict({STATE_KEY: torch.full((n, 2), float(attempt)), ACTION_KEY: torch.zeros(n, 7),
                             SUCCESS_KEY: torch.zeros(n, 1, dtype=torch.bool)}, [n])
        return frames, (attempt + k) % 3 != 0

    return collect_shard(task, cfg, shard_dir, progress, FakeLiberoEnv(), run, name=f"task_{k}",
                         instruction=f"do task {k}", views=[], fps=20.0, source="libero", benchmark="libero")


class TestShardedCollection:
    def test_report_in_meta_and_markdown_and_resume(self, tmp_path, monkeypatch):
        cfg = LiberoCollectConfig(tasks=["libero_object/0", "libero_object/1"], episodes_per_task=2, render=False,
                                  max_attempts_per_task=3)
        kw = dict(fps=20.0, source="libero", num_workers=0, progress=False)
        out = collect_sharded(cfg, _fake_task, tmp_path / "ds", **kw)
        meta = EdarDataset(out).meta
        # task 0 fails attempt 0 (then 2 successes in 3 attempts); task 1 succeeds attempts 0 and 1
        report = meta.collection["expert_success"]
        assert report["libero_object/0"] | {"instruction": None} == {
            "name": "task_0", "instruction": None, "attempts": 3, "successes": 2, "rate": 2 / 3, "kept": 2}
        assert (report["libero_object/1"]["attempts"], report["libero_object/1"]["rate"]) == (2, 1.0)
        assert meta.dropped_per_task == {"task_0": 1, "task_1": 0} and meta.benchmark == "libero"
        assert meta.tasks == ["task_0", "task_1"] and meta.instructions == ["do task 0", "do task 1"]
        md = (out / REPORT_NAME).read_text()
        assert "| libero_object/0 | do task 0 | 3 | 2 | 66.7% | 2 |" in md and "| all | | 5 | 4 | 80.0% | 4 |" in md
        assert {k: v for k, v in meta.collection.items() if k not in ("fps", "expert_success")} == asdict(cfg)

        # a killed run keeps its finished shards; the rerun collects the rest only, and reports every task
        calls = []

        def crashing(task, *args):
            calls.append(task)
            if task.endswith("/1"):
                raise KeyboardInterrupt
            return _fake_task(task, *args)

        with pytest.raises(KeyboardInterrupt):
            collect_sharded(cfg, crashing, tmp_path / "resumed", **kw)
        calls.clear()
        resumed = collect_sharded(cfg, lambda task, *args: calls.append(task) or _fake_task(task, *args),
                                  tmp_path / "resumed", **kw)
        assert calls == ["libero_object/1"]
        assert EdarDataset(resumed).meta.collection["expert_success"] == report
        assert (EdarDataset(resumed).frames == EdarDataset(out).frames).all()

    def test_markdown_table(self):
        table = expert_success_table({"libero_object/0": {"instruction": "pick", "attempts": 2, "successes": 1,
                                                          "rate": 0.5, "kept": 1}})
        assert table.splitlines()[2] == "| libero_object/0 | pick | 2 | 1 | 50.0% | 1 |"


# ----------------------------------------------------------------------------------------------- real LIBERO
@pytest.mark.libero
@pytest.mark.slow
@pytest.mark.skipif(not _has_libero, reason="needs LIBERO (the libero extra)")
class TestRealCollection:
    def test_short_collection_loads_like_the_eval_env_and_trains(self, tmp_path):
        from edar_rl.context import ContextSpec, check_context
        from edar_rl.data.format import load_dataset
        from edar_rl.envs.cameras import dataset_benchmark
        from edar_rl.envs.libs.libero import LiberoEnv

        kw = dict(task_ids=[0], image_size=32, num_workers=0, progress=False, max_episode_steps=6, keep_failed=True)
        ds = load_dataset(collect_libero_demos(["libero_object"], 1, tmp_path / "a", **kw))
        m = ds.meta
        assert m.tasks == ["pick_up_the_alphabet_soup_and_place_it_in_the_basket"]
        assert m.instructions == ["pick up the alphabet soup and place it in the basket"]
        assert m.instruction_of_episode(0) == m.instructions[0]
        assert (m.source, dataset_benchmark(m), m.fps, m.views, m.image_size) == (
            "libero", "libero", 20.0, ["agentview", "robot0_eye_in_hand"], [32, 32])
        f = ds.frames
        assert len(ds) == 6 and f[IMAGE_KEY].shape[1:] == (2, 3, 32, 32) and f[STATE_KEY].shape[1:] == (8,)
        # the privileged observation by default: the same 50 values for every task
        assert m.sim_state_dim == 50 and m.collection["sim_state_layout"] == "privileged"
        assert f[ACTION_KEY].shape[1:] == (7,) and f[ACTION_KEY].abs().max() <= 1
        assert torch.equal(f[SIM_STATE_KEY][:, :8], f[STATE_KEY]) and (f[SIM_STATE_KEY][:, 21] == 1).all()
        assert m.collection["expert_success"]["libero_object/0"]["attempts"] == 1
        assert (tmp_path / "a" / REPORT_NAME).exists()
        # the first frame is what the evaluation env shows an agent at initial state 0 (upright, same names, same
        # render settings: Agent.make_libero_env renders with render_quality="default")
        env = LiberoEnv("libero_object", 0, image_size=32, render_quality="default", episode_index=0)
        try:
            first = env.reset()
        finally:
            env.close()
        assert torch.equal(first[IMAGE_KEY], f[IMAGE_KEY][0]) and torch.allclose(first[STATE_KEY], f[STATE_KEY][0])
        # accepted by the checks train-edar / train-policy run on a dataset
        check_context(ContextSpec(kind="images", camera_names=tuple(m.views), image_size=32), m, where="the dataset")
        # same seed -> identical dataset
        again = load_dataset(collect_libero_demos(["libero_object"], 1, tmp_path / "b", **kw))
        assert (again.frames == f).all() and json.loads((tmp_path / "b" / "meta.json").read_text())["episodes"] == \
            json.loads((tmp_path / "a" / "meta.json").read_text())["episodes"]

    def test_one_successful_state_only_episode(self, tmp_path):
        from edar_rl.context import ContextSpec, check_context

        path = collect_libero_demos(["libero_object"], 1, tmp_path / "s", task_ids=[0], render=False, num_workers=0,
                                    progress=False, steps_after_success=4)
        ds = EdarDataset(path)
        (ep,) = ds.meta.episodes
        succ = ds.frames[SUCCESS_KEY][:, 0]
        assert ep.success and succ[-4:].all() and not succ[:-4].any()
        assert IMAGE_KEY not in ds.frames.keys(True) and ds.meta.views == []
        assert set(ds.frames[ACTION_KEY][:, 6].tolist()) == {-1.0, 1.0}  # the gripper only opens or closes
        report = ds.meta.collection["expert_success"]["libero_object/0"]
        assert (report["attempts"], report["successes"], report["rate"]) == (1, 1, 1.0)
        check_context(ContextSpec.for_dataset(path, kind="sim_state"), ds.meta)

    def test_refusals_with_the_simulator(self, tmp_path):
        with pytest.raises(ValueError, match=r"libero_goal/0 \('open the middle drawer of the cabinet'\).* the "
                                             r"scripted expert collects tasks \[.*\] of libero_goal"):
            collect_libero_demos(["libero_goal"], 1, tmp_path / "g", task_ids=[0], num_workers=0, progress=False)
        assert not list(tmp_path.iterdir())
