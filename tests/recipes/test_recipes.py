"""Recipes: every config composes, every recipe runs on its toy config, training resumes identically."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from omegaconf import OmegaConf
import torch
from safetensors.torch import load_file

from edar_rl.checkpoint import CheckpointError
from edar_rl.cli import COMMANDS, compose_config, config_dir, main

CONFIGS = sorted(p.relative_to(config_dir()).with_suffix("").as_posix() for p in config_dir().rglob("*.yaml"))
PRIMARY = sorted(p.stem for p in config_dir().glob("*.yaml"))


class TestConfigs:
    @pytest.mark.parametrize("name", PRIMARY)
    def test_primary_config_composes(self, name):
        cfg = compose_config(name)
        assert cfg is not None and len(cfg) > 0

    @pytest.mark.parametrize("name", [c for c in CONFIGS if c.startswith("paper/")])
    def test_paper_recipes_compose(self, name):
        cfg = compose_config("train_edar", [f"+paper={name.split('/')[1]}"])
        assert cfg.model.preset == "paper" and cfg.optim.steps == 100_000
        assert tuple(cfg.optim.betas) == (0.9, 0.99)

    @pytest.mark.parametrize("overrides", [["+paper=calvin", "model=cpu_tiny", "policy=cpu_small"],
                                           ["model=cpu_tiny", "policy=cpu_small", "+paper=calvin"]])
    def test_a_size_chosen_beside_a_paper_recipe_is_kept(self, overrides):
        cfg = compose_config("train_policy", overrides)
        assert (cfg.model.preset, cfg.policy.preset) == ("cpu_tiny", "cpu_small")
        # the recipe's other values stay (CALVIN's lambda 0.1 and 7-d latents, execute 8 of 16)
        assert (cfg.model.effect_weight, cfg.model.latent_dim, cfg.policy.n_exec, cfg.optim.steps) == (0.1, 7, 8, 100_000)
        assert compose_config("train_edar", ["+paper=libero", "model=cpu_small"]).model.preset == "cpu_small"
        # an explicit preset still decides; without a size choice the recipe's paper preset
        assert compose_config("train_edar", ["+paper=libero", "model=cpu_small", "model.preset=cpu_tiny"]).model.preset == "cpu_tiny"
        assert compose_config("train_policy", ["+paper=libero"]).policy.preset == "paper"
        assert compose_config("train_edar", ["model=cpu_tiny"]).model.preset == "cpu_tiny"

    def test_a_context_chosen_beside_a_paper_recipe_is_kept_whole(self):
        ctx = compose_config("train_edar", ["+paper=libero", "context=images_random_conv"]).context
        # the option's encoder with the option's kwargs only (not EfficientNet's stage/token_norm mixed in)
        assert (ctx.kind, ctx.encoder, ctx.image_size) == ("images", "offline", 64)
        assert OmegaConf.to_container(ctx.encoder_kwargs) == {"token_grid": 2}
        assert compose_config("train_edar", ["+paper=libero"]).context.encoder == "efficientnet_lite0"
        # a key given explicitly still decides
        assert compose_config("train_edar", ["+paper=libero", "context=images_random_conv",
                                             "context.image_size=32"]).context.image_size == 32

    def test_every_recipe_has_a_toy_config(self):
        for _, config in COMMANDS.values():
            assert (config_dir() / f"{config}_toy.yaml").exists(), config

    @pytest.mark.parametrize("name", [c for c in CONFIGS if "/" in c and not c.startswith("paper/")])
    def test_every_group_option_composes(self, name):
        group, option = name.split("/")
        # the demo config holds every group (and optim twice: stage 1 and stage 2)
        cfg = compose_config("demo", [f"{group}={option}"])
        assert cfg[group] is not None
        if group == "optim":
            assert compose_config("demo", [f"optim@policy_optim={option}"]).policy_optim is not None


@pytest.fixture(scope="module")
def toy_runs(tmp_path_factory):
    """collect -> train-edar -> train-policy -> evaluate on the toy configs, real Meta-World."""
    root = tmp_path_factory.mktemp("recipes")
    data, edar, pol, ev = root / "data", root / "edar", root / "policy", root / "eval"
    assert main(["collect", "--config", "collect_toy", f"out_dir={data}", "num_workers=1", "progress=false"]) == 0
    assert main(["train-edar", "--config", "train_edar_toy", f"data.dir={data}", f"out_dir={edar}",
                 "logger.progress=false"]) == 0
    assert main(["train-policy", "--config", "train_policy_toy", f"data.dir={data}", f"edar_dir={edar}/edar",
                 f"out_dir={pol}", "logger.progress=false"]) == 0
    assert main(["evaluate", "--config", "evaluate_toy", f"agent_dir={pol}/agent", f"out_dir={ev}",
                 "progress=false"]) == 0
    return root


@pytest.mark.metaworld
@pytest.mark.slow
class TestToyRecipes:
    def test_outputs(self, toy_runs):
        assert (toy_runs / "data" / "meta.json").exists()
        assert (toy_runs / "edar" / "edar" / "model.safetensors").exists()
        from edar_rl.trainer import read_scalars

        edar_metrics = read_scalars(toy_runs / "edar")  # TorchRL CSVLogger files under edar/metrics/
        assert [s for s, _ in edar_metrics["train/loss"]] == [5, 10, 15, 20]  # log_every=5, 20 steps
        assert {"train/loss_act", "train/loss_eff", "train/lr", "time/seconds"} <= set(edar_metrics)
        agent = toy_runs / "policy" / "agent"
        assert (agent / "model.safetensors").exists() and (agent / "edar" / "config.json").exists()
        assert [s for s, _ in read_scalars(toy_runs / "policy")["eval/success_rate"]] == [10, 20]  # periodic eval
        results = json.loads((toy_runs / "eval" / "results.json").read_text())
        assert len(results["episodes"]) == 2
        assert (toy_runs / "eval" / "results.md").read_text().strip()

    def test_agent_refuses_env_with_other_action_dim(self, toy_runs):
        from edar_rl.agent import Agent

        agent = Agent.from_pretrained(toy_runs / "policy" / "agent")
        assert agent.action_dim == 4
        agent.action_dim = 7  # as if trained on LIBERO's 7-d actions
        with pytest.raises(ValueError, match="acts with 7-d actions.*env takes 4-d"):
            agent.make_metaworld_env("reach-v3")

    def test_resume_refuses_other_model(self, toy_runs, capsys):
        args = ["train-edar", "--config", "train_edar_toy", f"data.dir={toy_runs / 'data'}",
                f"out_dir={toy_runs / 'edar'}", "model=cpu_small", "logger.progress=false"]
        assert main(args) == 2  # an expected mistake: one line on stderr, the run folder kept as it was
        assert "edar-rl train-edar: error: " in capsys.readouterr().err
        with pytest.raises(CheckpointError, match="different model configuration"):
            main([*args, "--debug"])
        assert (toy_runs / "edar" / "edar" / "model.safetensors").exists()


    def test_evaluate_films_episodes_and_a_failed_video_keeps_the_result(self, toy_runs, tmp_path, monkeypatch):
        imageio = pytest.importorskip("imageio.v2")
        pytest.importorskip("imageio_ffmpeg")
        agent = toy_runs / "policy" / "agent"
        base = ["evaluate", "--config", "evaluate_toy", f"agent_dir={agent}", "progress=false", "video_episodes=1"]
        assert main([*base, f"out_dir={tmp_path / 'filmed'}"]) == 0
        records = json.loads((tmp_path / "filmed" / "results.json").read_text())["episodes"]
        filmed = [r for r in records if "video" in r]
        assert [(r["task"], r["episode_index"]) for r in filmed] == [("reach-v3", 0)]  # video_episodes=1: episode 0
        video = Path(filmed[0]["video"])
        assert video.suffix == ".mp4" and video.parent == tmp_path / "filmed" / "videos"
        frames = imageio.mimread(video)
        assert len(frames) == filmed[0]["length"] + 1 and frames[0].shape[-1] == 3  # one frame per executed chunk
        reference = json.loads((toy_runs / "eval" / "results.json").read_text())["episodes"]
        assert _det(records) == _det(reference), "filming does not change the episodes"

        from edar_rl.eval import episode

        def broken(*args, **kwargs):
            raise OSError("disk full")

        monkeypatch.setattr(episode, "save_video", broken)  # evaluate_toy runs in this process (num_workers=0)
        assert main([*base, f"out_dir={tmp_path / 'broken'}"]) == 0
        records = json.loads((tmp_path / "broken" / "results.json").read_text())["episodes"]
        assert records[0]["video_error"] == "OSError: disk full" and "video" not in records[0]
        assert _det(records) == _det(reference), "the episode's result stands"

    @pytest.mark.ray
    def test_evaluate_on_ray_gives_the_process_records(self, toy_runs, tmp_path):
        ray = pytest.importorskip("ray")
        assert not ray.is_initialized()
        try:
            assert main(["evaluate", "--config", "evaluate_toy", f"agent_dir={toy_runs / 'policy' / 'agent'}",
                         f"out_dir={tmp_path / 'ray'}", "progress=false", "backend=ray", "num_workers=2"]) == 0
        finally:
            ray.shutdown()
        got = json.loads((tmp_path / "ray" / "results.json").read_text())["episodes"]
        reference = json.loads((toy_runs / "eval" / "results.json").read_text())["episodes"]
        assert _det(got) == _det(reference)


def _det(records: list[dict]) -> list[dict]:
    from edar_rl.eval.runner import DETERMINISTIC_FIELDS

    return [{k: r.get(k) for k in DETERMINISTIC_FIELDS} for r in records]


def _edar_cmd(data: Path, out: Path, steps: int) -> list[str]:
    return [sys.executable, "-m", "edar_rl.cli", "train-edar", "--config", "train_edar_toy", f"data.dir={data}",
            f"out_dir={out}", f"optim.steps={steps}", "logger.checkpoint_every=25", "logger.log_every=25",
            "logger.progress=false"]


@pytest.mark.metaworld
@pytest.mark.slow
def test_killed_training_resumes_identically(toy_runs, tmp_path):
    """Kill stage-1 training mid-run with SIGKILL, rerun: the final weights equal an uninterrupted run."""
    data, steps = toy_runs / "data", 400
    env = {**os.environ, "PYTHONHASHSEED": "0"}
    subprocess.run(_edar_cmd(data, tmp_path / "straight", steps), check=True, env=env, capture_output=True)

    killed = tmp_path / "killed"
    proc = subprocess.Popen(_edar_cmd(data, killed, steps), env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    state = killed / "training_state" / "state.json"
    deadline = time.monotonic() + 120
    while not state.exists() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert state.exists(), "no checkpoint was written before the kill"
    killed_at = json.loads(state.read_text())["step"]
    assert killed_at < steps, "the run finished before it could be killed; raise steps"
    subprocess.run(_edar_cmd(data, killed, steps), check=True, env=env, capture_output=True)

    a = load_file(tmp_path / "straight" / "edar" / "model.safetensors")
    b = load_file(killed / "edar" / "model.safetensors")
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


@pytest.mark.metaworld
@pytest.mark.slow
def test_demo_toy_with_image_context(tmp_path):
    """The main job's orchestration on the paper's setting (two rendered views, visual tokens), toy sizes."""
    out = tmp_path / "demo"
    assert main(["demo", "--config", "demo_toy", "context=images", "context.image_size=32", f"out_dir={out}",
                 "eval.num_workers=1"]) == 0
    results = json.loads((out / "results.json").read_text())
    assert set(results["rows"]) == {"EDAR latent policy", "raw-action baseline"}
    assert "| EDAR latent policy |" in (out / "results.md").read_text()
    agent = json.loads((out / "policy_latent" / "agent" / "config.json").read_text())
    assert agent["metadata"]["context"]["kind"] == "images"
    from edar_rl.context import ContextSpec, feature_cache_dir

    cache = feature_cache_dir(out / "data", ContextSpec.from_dict(agent["metadata"]["context"]))
    assert (cache / "manifest.json").is_file(), "image tokens come from the feature cache"
    assert not (out / "data" / "features").exists(), "the cache is not written into the dataset"
    # a rerun skips every finished step and reproduces the table
    assert main(["demo", "--config", "demo_toy", "context=images", "context.image_size=32", f"out_dir={out}",
                 "eval.num_workers=1"]) == 0
    assert json.loads((out / "results.json").read_text())["rows"] == results["rows"]
    # a plot and one short video per policy next to results.md, named in it
    assert (out / "results.png").stat().st_size > 0
    assert {Path(p).name for p in results["videos"].values()} == {"video_edar_latent_policy.mp4",
                                                                   "video_raw_action_baseline.mp4"}
    assert all(Path(p).stat().st_size > 0 for p in results["videos"].values())
    assert "results.png" in (out / "results.md").read_text() and "video_edar_latent_policy.mp4" in (
        out / "results.md").read_text()


class TestConvert:
    def test_convert_then_train_reads_it(self, tmp_path, capsys):
        import sys

        sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "data"))
        from test_calvin import write_calvin

        write_calvin(tmp_path / "task_D_D" / "training")
        out = tmp_path / "calvin_D"
        # before conversion, a training command is told how to convert the folder
        assert main(["train-edar", "--config", "train_edar_toy", f"data.dir={tmp_path / 'task_D_D' / 'training'}",
                     f"out_dir={tmp_path / 'edar'}", "logger.progress=false"]) == 2
        assert "it is a calvin dataset: convert it first with `edar-rl convert src=" in capsys.readouterr().err
        assert main(["convert", "--config", "convert_toy", f"src={tmp_path / 'task_D_D'}", f"out_dir={out}",
                     "image_size=16"]) == 0
        meta = json.loads((out / "meta.json").read_text())
        assert meta["source"] == "calvin" and len(meta["episodes"]) == 2 and meta["image_size"] == [16, 16]
        # an option of another format, and a missing src, are one-line errors
        assert main(["convert", f"src={tmp_path / 'task_D_D'}", f"out_dir={tmp_path / 'x'}", "realign=false"]) == 2
        assert "['realign'] do not apply to calvin data" in capsys.readouterr().err
        assert main(["convert"]) == 2
        assert "src is not set" in capsys.readouterr().err


def test_sim_state_context_takes_the_benchmarks_segments(tmp_path):
    import sys

    from edar_rl.data.calvin import convert_calvin
    from edar_rl.recipes.utils import make_context_spec
    from edar_rl.vision import CALVIN_STATE_SEGMENTS, METAWORLD_STATE_SEGMENTS

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "data"))
    from test_calvin import write_calvin

    write_calvin(tmp_path / "training")
    data = convert_calvin(tmp_path / "training", tmp_path / "calvin", image_size=8)
    context = compose_config("train_edar", ["context=sim_state", f"data.dir={data}"]).context
    assert make_context_spec(context, data).segments == CALVIN_STATE_SEGMENTS
    assert make_context_spec(context).segments == METAWORLD_STATE_SEGMENTS


class TestEvaluateBenchmarks:
    def test_missing_simulator_or_unknown_benchmark_is_one_line(self, tmp_path, capsys):
        import importlib.util

        (tmp_path / "agent").mkdir()
        for benchmark, module, needs in (("libero", "libero", "needs LIBERO"), ("calvin", "calvin_env", "needs calvin_env")):
            if importlib.util.find_spec(module) is not None:
                continue
            assert main(["evaluate", f"benchmark={benchmark}", f"agent_dir={tmp_path / 'agent'}"]) == 2
            err = capsys.readouterr().err
            assert needs in err and 'pip install "torch==2.13.0" -e' in err
        assert main(["evaluate", "benchmark=maniskill", f"agent_dir={tmp_path / 'agent'}"]) == 2
        assert "benchmark='maniskill' is not one of" in capsys.readouterr().err

    def test_benchmark_sections_compose(self):
        cfg = compose_config("evaluate", ["benchmark=libero", "libero.task_ids=[0]", "libero.num_init_states=2",
                                          "calvin.num_chains=3"])
        assert cfg.benchmark == "libero" and list(cfg.libero.task_ids) == [0] and cfg.calvin.num_chains == 3

    @pytest.mark.parametrize("paper", ["libero", "calvin"])
    def test_paper_benchmarks_see_images(self, paper):
        for command in ("train_edar", "train_policy"):
            cfg = compose_config(command, [f"+paper={paper}"])
            assert cfg.context.kind == "images" and cfg.context.encoder == "efficientnet_lite0"
