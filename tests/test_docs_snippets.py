"""The docs pages' Python blocks run as written (the tutorials run when the docs build: ``./run.sh docs``).

Every ```python block of ``docs/**/*.md`` is listed in ``BLOCKS`` by its page and first line (a new block fails
``test_every_block_is_listed`` until it gets a test). Blocks that need a trained agent get a toy one trained
here on a synthetic dataset, the way the "Train from Python" tutorial does; budgets that take minutes (SB3's
``learn``, latent SAC's env steps) are the only things cut. Shell blocks are commands, not run.
"""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import pytest

DOCS = Path(__file__).resolve().parents[1] / "docs"
_has_mw = importlib.util.find_spec("metaworld") is not None
_has_sb3 = importlib.util.find_spec("stable_baselines3") is not None

#: (page, first line of the block) -> the test that runs it
BLOCKS = {
    ("index.md", "from edar_rl.envs import MetaWorldEnv, LatentActionTransform"): "test_index_block_appends_both_transforms",
    ("concepts.md", "from edar_rl import keys"): "test_keys_block",
    ("concepts.md", "from edar_rl.agent import Agent"): "test_agent_block",
    ("how-to/images-and-encoders.md", "import torch"): "test_encoder_block",
    ("how-to/fine-tuning.md", "from edar_rl.finetune.latent_sac import train_metaworld_sac"): "test_latent_sac_block",
    ("how-to/fine-tuning.md", "from stable_baselines3 import SAC"): "test_sb3_block",
}


def _all_blocks() -> dict[tuple[str, str], str]:
    blocks = {}
    for page in sorted(DOCS.rglob("*.md")):
        if "_build" in page.parts or "generated" in page.parts:
            continue
        for code in re.findall(r"```python\n(.*?)```", page.read_text(), re.S):
            blocks[(page.relative_to(DOCS).as_posix(), code.splitlines()[0])] = code
    return blocks


def _run(key: tuple[str, str], namespace: dict) -> dict:
    exec(compile(_all_blocks()[key], str(DOCS / key[0]), "exec"), namespace)  # noqa: S102 - the docs' own code
    return namespace


def test_every_block_is_listed():
    assert sorted(_all_blocks()) == sorted(BLOCKS)


def test_keys_block():
    _run(("concepts.md", "from edar_rl import keys"), {})


def test_encoder_block():
    out = _run(("how-to/images-and-encoders.md", "import torch"), {})
    assert out["tokens"].ndim == 3 and out["tokens"].shape[0] == 1  # [B, N, D]


@pytest.fixture(scope="module")
def agent(tmp_path_factory):
    """A toy agent with Meta-World's sizes (4-d actions, 39-d state), trained in seconds on synthetic data."""
    from edar_rl.agent import Agent
    from edar_rl.context import ContextSpec
    from edar_rl.data.synthetic import write_synthetic_dataset
    from edar_rl.data.training_batches import context_shape, make_chunk_dataset
    from edar_rl.modules import EDAR, EDARConfig
    from edar_rl.trainer import seed_everything, train_edar, train_policy

    root = tmp_path_factory.mktemp("docs")
    seed_everything(0)
    spec = ContextSpec(kind="sim_state")
    ds = make_chunk_dataset(write_synthetic_dataset(root / "data"), spec, chunk_size=8)
    n, d = context_shape(ds, spec)
    edar = EDAR(EDARConfig.from_preset("cpu_tiny", action_dim=ds.action_dim, chunk_size=8, context_dim=d, num_context_tokens=n))
    train_edar(edar, ds, context=spec, out_dir=root / "edar", steps=10, batch_size=8, progress=False)
    summary = train_policy(ds, context=spec, edar=edar, out_dir=root / "policy", preset="cpu_tiny", steps=10,
                           batch_size=8, n_exec=4, stats_samples=32, progress=False)
    return Agent.from_pretrained(summary["agent_dir"], device="cpu"), summary["agent_dir"]


@pytest.mark.metaworld
@pytest.mark.skipif(not _has_mw, reason="needs metaworld (pip install -e '.[metaworld]')")
def test_index_block_appends_both_transforms(agent):
    from torchrl.envs import TransformedEnv
    from torchrl.envs.utils import check_env_specs

    from edar_rl.keys import LATENT_KEY
    from edar_rl.modules import EDAR, EDARConfig

    cfg = EDARConfig.from_preset("cpu_tiny", action_dim=4, chunk_size=16, context_dim=8, num_context_tokens=2)
    edar = EDAR(cfg, metadata={"normalization": agent[0].normalization.to_dict()})
    env = _run(("index.md", "from edar_rl.envs import MetaWorldEnv, LatentActionTransform"), {"edar": edar})["env"]
    try:
        assert isinstance(env, TransformedEnv) and LATENT_KEY in env.full_action_spec.keys(True, True)
        check_env_specs(env)
    finally:
        env.close()


@pytest.mark.metaworld
@pytest.mark.skipif(not _has_mw, reason="needs metaworld (pip install -e '.[metaworld]')")
def test_agent_block(agent):
    out = _run(("concepts.md", "from edar_rl.agent import Agent"), {"agent_dir": agent[1]})
    assert 1 <= out["rollout"].shape[0] <= 4
    out["env"].close()


@pytest.mark.metaworld
@pytest.mark.skipif(not _has_mw, reason="needs metaworld (pip install -e '.[metaworld]')")
def test_latent_sac_block(agent, monkeypatch, tmp_path):
    import edar_rl.finetune.latent_sac as latent_sac

    real, calls = latent_sac.train_metaworld_sac, []

    def short(task, **kwargs):  # the page's 50k env steps take hours: 24, one 24-step evaluation episode
        calls.append(kwargs["env_steps"])
        kwargs.update(env_steps=24, max_episode_steps=24, eval_episodes=1, eval_every=24, checkpoint_every=24,
                      hidden=32, depth=1, batch_size=8, learning_starts=4, utd_ratio=1)
        return real(task, **kwargs)

    monkeypatch.setattr(latent_sac, "train_metaworld_sac", short)
    monkeypatch.chdir(tmp_path)
    out = _run(("how-to/fine-tuning.md", "from edar_rl.finetune.latent_sac import train_metaworld_sac"), {"agent": agent[0]})
    assert calls == [50_000] and 0.0 <= out["summary"]["final"]["success_rate"] <= 1.0


@pytest.mark.metaworld
@pytest.mark.skipif(not (_has_mw and _has_sb3), reason="needs metaworld and stable-baselines3")
def test_sb3_block(agent, monkeypatch):
    import stable_baselines3

    calls = []

    class ShortSAC(stable_baselines3.SAC):
        def learn(self, total_timesteps, **kwargs):  # the page's budget takes minutes: 16 gym steps
            calls.append(total_timesteps)
            return super().learn(16, **kwargs)

    monkeypatch.setattr(stable_baselines3, "SAC", ShortSAC)
    out = _run(("how-to/fine-tuning.md", "from stable_baselines3 import SAC"), {"agent": agent[0]})
    assert calls == [10_000] and out["gym_env"].observation_space is not None


def test_results_at_a_glance_links_resolve():
    """Every ``(#anchor)`` of benchmarks/RESULTS.md names one of its headings (GitHub's anchors)."""
    text = (DOCS.parent / "benchmarks" / "RESULTS.md").read_text()
    anchors = {re.sub(r"[^\w\- ]", "", h.strip().lower()).replace(" ", "-") for h in re.findall(r"^#+ (.*)$", text, re.M)}
    links = set(re.findall(r"\]\(#([^)]+)\)", text))
    assert links and links <= anchors, sorted(links - anchors)
