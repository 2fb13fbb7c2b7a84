"""``edar-rl``'s one error path: each expected mistake is one line on stderr and exit status 2, nothing left behind."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from edar_rl import cli
from edar_rl.checkpoint import CheckpointError
from edar_rl.data.synthetic import write_synthetic_dataset
from edar_rl.errors import ConfigError, UserError, UserKeyError, UserValueError, format_user_error
from edar_rl.config_validation import check_config, context_from_dataset, usable_cpus


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return write_synthetic_dataset(tmp_path_factory.mktemp("cli") / "syn", episode_lengths=(12, 9), image_size=8)


def run(capsys, *argv: str) -> tuple[int, str]:
    rc = cli.main(list(argv))
    err = capsys.readouterr().err
    return rc, err


def assert_one_line_error(rc: int, err: str, command: str, *parts: str) -> None:
    assert rc == 2
    line = f"edar-rl {command}: error: "
    assert line in err and "Traceback" not in err, err
    (msg,) = [ln for ln in err.splitlines() if ln.startswith(line)]
    assert " — " in msg, msg  # what is wrong — what to do
    for part in parts:
        assert part in msg, (part, msg)


class TestUserError:
    def test_message_and_types(self):
        err = UserKeyError("unknown view 'x'", hint="choose among ['a']")
        assert str(err) == "unknown view 'x' — choose among ['a']" and isinstance(err, KeyError)
        assert format_user_error("evaluate", UserValueError("bad\n  value.", hint="fix it")) == (
            "edar-rl evaluate: error: bad value — fix it")
        assert issubclass(CheckpointError, UserError) and issubclass(CheckpointError, RuntimeError)

    def test_pickles_with_its_hint(self):
        import pickle

        err = pickle.loads(pickle.dumps(ConfigError("a", hint="b")))
        assert str(err) == "a — b"


class TestConfigErrors:
    def test_typo_is_refused_with_the_closest_key(self, capsys, tmp_path):
        for typo in ("optim.stepz=10", "+optim.stepz=10", "++optim.stepz=10"):
            rc, err = run(capsys, "train-edar", "--config", "train_edar_toy", typo, f"out_dir={tmp_path / 'o'}")
            assert_one_line_error(rc, err, "train-edar", "unknown config key 'optim.stepz'",
                                  "did you mean 'optim.steps'", "keys under 'optim'")
        assert not (tmp_path / "o").exists()

    def test_unknown_section_lists_the_top_level_keys(self, capsys):
        rc, err = run(capsys, "evaluate", "+evall.seed=3")
        assert_one_line_error(rc, err, "evaluate", "unknown config key 'evall.seed'", "top-level keys", "agent_dir")

    @pytest.mark.parametrize("argv, parts", [
        (["train-edar", "optim.steps=-5"], ["optim.steps=-5 is out of range", "must be an integer > 0"]),
        (["finetune", "demo_ratio=1.5"], ["demo_ratio=1.5", "in [0, 1]"]),
        (["train-policy", "policy.n_exec=20"], ["policy.n_exec=20 is larger than data.chunk_size=16"]),
        (["train-policy", "policy.attention=full"], ["policy.conditioning=adaln needs policy.attention=prefix",
                                                     "policy.conditioning=tokens"]),
        (["train-edar", "model.preset=cpu_smal"], ["model.preset='cpu_smal' is not one of", "did you mean 'cpu_small'"]),
        (["train-edar", "context=imagez"], ["unknown option context=imagez", "did you mean 'images'"]),
        (["train-edar", "--config", "train_edar_tiny"], ["no config named 'train_edar_tiny'", "train_edar_toy"]),
        (["train-edar", "optim.steps=["], ["cannot read the override 'optim.steps=['"]),
        (["train-edar", "paper=metaworld"], ["paper", "+paper=metaworld"]),  # a group outside the defaults needs +
    ])
    def test_bad_values_and_names(self, capsys, argv, parts):
        rc, err = run(capsys, *argv, "--cfg")
        assert_one_line_error(rc, err, argv[0], *parts)

    def test_valid_spellings_still_compose(self):
        cfg = cli.compose_config("train_policy", ["+policy.backbone={hidden_dim:64,depth:3}", "+policy.stats_samples=64"])
        assert cfg.policy.backbone.hidden_dim == 64 and cfg.policy.stats_samples == 64
        # free keyword arguments of the encoder, with or without +
        cfg = cli.compose_config("train_edar", ["context=images", "context.encoder_kwargs.pretrained_path=/w"])
        assert cfg.context.encoder_kwargs.pretrained_path == "/w"
        cfg = cli.compose_config("train_edar", ["context=images", "context.encoder=dinov3", "~context.encoder_kwargs",
                                                "+context.encoder_kwargs.pretrained_path=/w"])
        assert OmegaConf.to_container(cfg.context.encoder_kwargs) == {"pretrained_path": "/w"}
        assert cli.compose_config("train_edar", ["+paper=metaworld"]).model.preset == "paper"

    def test_num_workers_capped_at_usable_cores(self, caplog):
        cfg = cli.compose_config("evaluate", ["num_workers=64"])
        with caplog.at_level(logging.WARNING):
            check_config(cfg)
        assert cfg.num_workers == usable_cpus()
        assert "num_workers=64 is more than the" in caplog.text
        demo = check_config(cli.compose_config("demo", ["eval.num_workers=64", "collect.num_workers=64"]))
        assert demo.eval.num_workers == demo.collect.num_workers == usable_cpus()
        ray = check_config(cli.compose_config("evaluate", ["num_workers=64", "backend=ray", "ray_address=auto"]))
        assert ray.num_workers == 64  # a Ray cluster has cores of its own
        with pytest.raises(ConfigError, match=r"backend='rai' is not one of \['process', 'ray'\]"):
            check_config(cli.compose_config("evaluate", ["backend=rai"]))


class TestDatasetChecks:
    def test_camera_names_taken_from_the_dataset_when_unset(self, dataset):
        cfg = cli.compose_config("train_edar", ["context=images", f"data.dir={dataset}"])
        assert list(cfg.context.camera_names) == ["corner", "corner2"]
        context_from_dataset(cfg, explicit={"context", "data.dir"})
        assert list(cfg.context.camera_names) == ["view0", "view1"] and cfg.context.image_size == 8

    def test_explicit_camera_names_are_checked(self, capsys, dataset, tmp_path):
        rc, err = run(capsys, "train-edar", "--config", "train_edar_toy", "context=images", f"data.dir={dataset}",
                      "context.camera_names=[corner,corner2]", f"out_dir={tmp_path / 'o'}")
        assert_one_line_error(rc, err, "train-edar", "context.camera_names=['corner', 'corner2'] are not the views",
                              "context.camera_names=[view0,view1]")
        rc, err = run(capsys, "train-edar", "--config", "train_edar_toy", "context=images", f"data.dir={dataset}",
                      "context.image_size=64", f"out_dir={tmp_path / 'o'}")
        assert_one_line_error(rc, err, "train-edar", "context.image_size=64", "stores 8-px images",
                              "context.image_size=8")
        assert not (tmp_path / "o").exists()

    def test_sim_state_needs_the_state(self, capsys, tmp_path):
        data = write_synthetic_dataset(tmp_path / "nosim", episode_lengths=(6,), sim_state_dim=0, image_size=8)
        rc, err = run(capsys, "train-edar", f"data.dir={data}", f"out_dir={tmp_path / 'o'}")
        assert_one_line_error(rc, err, "train-edar", "holds no simulator state", "context=images")

    def test_missing_and_damaged_datasets(self, capsys, tmp_path, dataset):
        rc, err = run(capsys, "train-edar", f"data.dir={tmp_path / 'nope'}")
        assert_one_line_error(rc, err, "train-edar", "is not an edar_rl dataset", "`edar-rl collect`")
        assert "python -m" not in err
        broken = tmp_path / "broken"
        broken.mkdir()
        (broken / "meta.json").write_text((dataset / "meta.json").read_text()[:40])
        rc, err = run(capsys, "train-edar", f"data.dir={broken}")
        assert_one_line_error(rc, err, "train-edar", "meta.json is corrupted", "re-collect or re-convert")
        rc, err = run(capsys, "summary", str(tmp_path / "nope"))
        assert_one_line_error(rc, err, "summary", "is not an edar_rl dataset")

    def test_damaged_checkpoint(self, capsys, tmp_path, dataset):
        edar = tmp_path / "edar"
        edar.mkdir()
        (edar / "config.json").write_text("{not json")
        (edar / "model.safetensors").write_bytes(b"")
        rc, err = run(capsys, "train-policy", f"data.dir={dataset}", f"edar_dir={edar}", f"out_dir={tmp_path / 'o'}")
        assert_one_line_error(rc, err, "train-policy", "config.json is not valid JSON", "retrain")
        assert not (tmp_path / "o").exists()

    def test_missing_agent_and_stage_one(self, capsys, tmp_path, dataset):
        for command in ("evaluate", "finetune"):
            rc, err = run(capsys, command, f"agent_dir={tmp_path / 'none'}", f"out_dir={tmp_path / 'o'}")
            assert_one_line_error(rc, err, command, str(tmp_path / "none"), "train-policy")
            assert not (tmp_path / "o").exists()
        rc, err = run(capsys, "train-policy", "edar_dir=null", f"data.dir={dataset}", f"out_dir={tmp_path / 'o'}")
        assert_one_line_error(rc, err, "train-policy", "policy.interface=latent needs edar_dir=",
                              "policy.interface=raw_chunk")

    def test_unknown_task(self, capsys, tmp_path):
        rc, err = run(capsys, "collect", "tasks=[reach-v4]", f"out_dir={tmp_path / 'd'}")
        assert_one_line_error(rc, err, "collect", "Unknown Meta-World task 'reach-v4'", "Did you mean 'reach-v3'")

    def test_bad_teleop_noise_scale(self, capsys, tmp_path):
        rc, err = run(capsys, "collect", "tasks=[reach-v3]", "teleop_noise_scale=-0.5", f"out_dir={tmp_path / 'd'}")
        assert_one_line_error(rc, err, "collect", "teleop noise scale must be >= 0", "pass 0 for clean demos")
        assert not list(tmp_path.iterdir())  # nothing collected, no shard folder


class TestDebugAndUnexpected:
    def test_debug_shows_the_traceback(self, monkeypatch):
        with pytest.raises(ConfigError, match="unknown config key 'optim.stepz'"):
            cli.main(["train-edar", "optim.stepz=1", "--debug"])
        monkeypatch.setenv("HYDRA_FULL_ERROR", "1")
        with pytest.raises(ConfigError, match="optim.steps=-5 is out of range"):
            cli.main(["train-edar", "optim.steps=-5", "--cfg"])

    def test_unexpected_errors_keep_their_traceback(self, monkeypatch, tmp_path):
        def broken(cfg):
            raise RuntimeError("a bug")

        monkeypatch.setattr(cli, "recipe_main", lambda command: broken)
        with pytest.raises(RuntimeError, match="a bug"):
            cli.main(["evaluate", f"out_dir={tmp_path / 'o'}"])


class TestFailedRunsLeaveNothing:
    @staticmethod
    def fake_recipe(monkeypatch, *, files: tuple[str, ...], error: Exception):
        def recipe(cfg):
            out = Path(cfg.out_dir)
            for name in files:
                (out / name).parent.mkdir(parents=True, exist_ok=True)
                (out / name).write_text("x")
            raise error

        monkeypatch.setattr(cli, "recipe_main", lambda command: recipe)

    def test_created_out_dir_is_removed(self, monkeypatch, capsys, tmp_path):
        self.fake_recipe(monkeypatch, files=("metrics/scalars/train/loss.csv",), error=UserValueError("no", hint="x"))
        rc, err = run(capsys, "evaluate", f"out_dir={tmp_path / 'new'}")
        assert rc == 2 and not (tmp_path / "new").exists()
        self.fake_recipe(monkeypatch, files=(), error=RuntimeError("crash"))
        with pytest.raises(RuntimeError):
            cli.main(["evaluate", f"out_dir={tmp_path / 'new'}"])
        assert not (tmp_path / "new").exists()

    def test_resumable_and_existing_out_dirs_are_kept(self, monkeypatch, capsys, tmp_path):
        self.fake_recipe(monkeypatch, files=("training_state/state.json",), error=RuntimeError("killed"))
        with pytest.raises(RuntimeError):
            cli.main(["evaluate", f"out_dir={tmp_path / 'resume'}"])
        assert (tmp_path / "resume" / "training_state" / "state.json").exists()
        old = tmp_path / "old"
        old.mkdir()
        self.fake_recipe(monkeypatch, files=(), error=UserValueError("no", hint="x"))
        assert run(capsys, "evaluate", f"out_dir={old}")[0] == 2
        assert old.is_dir()


class TestFeatureCacheLocation:
    def test_cache_outside_the_dataset(self, dataset, tmp_path, monkeypatch):
        from edar_rl.context import ContextSpec, default_cache_root, feature_cache_dir
        from edar_rl.data.training_batches import make_chunk_dataset

        monkeypatch.setenv("EDAR_CACHE_DIR", str(tmp_path / "caches"))
        assert default_cache_root() == tmp_path / "caches"
        spec = ContextSpec(kind="images", camera_names=("view0", "view1"), image_size=8,
                           encoder_kwargs={"image_size": 16})
        before = sorted(p.name for p in dataset.iterdir())
        ds = make_chunk_dataset(dataset, spec, chunk_size=4, progress=False)
        where = feature_cache_dir(dataset, spec)
        assert where.is_relative_to(tmp_path / "caches") and (where / "manifest.json").is_file()
        assert json.loads((where / "manifest.json").read_text())["complete"]
        assert sorted(p.name for p in dataset.iterdir()) == before, "nothing is written into the dataset"
        assert ds.sample(2) is not None
        # another encoder setting gets a folder of its own; cache_root= overrides the default
        other = ContextSpec(kind="images", camera_names=("view0", "view1"), image_size=8,
                            encoder_kwargs={"image_size": 16, "token_grid": 2})
        assert feature_cache_dir(dataset, other) != where
        make_chunk_dataset(dataset, spec, chunk_size=4, progress=False, cache_root=tmp_path / "mine")
        assert feature_cache_dir(dataset, spec, root=tmp_path / "mine").is_dir()

    def test_check_context_refuses_other_views(self, dataset):
        from edar_rl.context import ContextSpec, check_context
        from edar_rl.data.format import EdarDataset

        meta = EdarDataset(dataset).meta
        with pytest.raises(ValueError, match=r"camera_names=\['corner'\] are not the views"):
            check_context(ContextSpec(kind="images", camera_names=("corner",), image_size=8), meta)
        check_context(ContextSpec(segments=((0, 39),)), meta)  # the whole 39-d state: fits
        with pytest.raises(ValueError, match="cuts a 50-d state into tokens, but the dataset stores a 39-d"):
            check_context(ContextSpec(segments=((0, 50),)), meta)


class TestEvaluateAndDemoOutputs:
    def test_video_episodes(self):
        from edar_rl.recipes.evaluate import video_episodes

        tasks = ["reach-v3", "push-v3"]
        assert video_episodes([], tasks, 3) == [] and video_episodes(None, tasks, 3) == []
        assert video_episodes(2, tasks, 3) == [("reach-v3", 0), ("reach-v3", 1), ("push-v3", 0), ("push-v3", 1)]
        assert video_episodes(9, tasks, 1) == [("reach-v3", 0), ("push-v3", 0)]
        assert video_episodes([["push-v3", 2]], tasks, 3) == [("push-v3", 2)]
        with pytest.raises(ConfigError, match=r"video_episodes entry \['push-v3', 3\] is not an evaluated episode"):
            video_episodes([["push-v3", 3]], tasks, 3)
        with pytest.raises(ConfigError, match="not an evaluated episode"):
            video_episodes([["door-open-v3", 0]], tasks, 3)

    def test_compile_option(self):
        from edar_rl.recipes.evaluate import compile_option

        assert [compile_option(v) for v in (False, True, "aot")] == [False, True, "aot"]
        with pytest.raises(ConfigError, match=r"compile='fast' is not a compile option"):
            compile_option("fast")

    def test_demo_plot(self, tmp_path):
        from edar_rl.recipes.demo import plot_results

        rows = {name: {"per_task": {"reach-v3": {"success_rate": a}, "push-v3": {"success_rate": b}}}
                for name, a, b in (("EDAR latent policy", 1.0, 0.5), ("raw-action baseline", 0.8, 0.1))}
        path = plot_results(rows, ["reach-v3", "push-v3"], tmp_path / "results.png")
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
