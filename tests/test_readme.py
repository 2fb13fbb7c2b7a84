"""The README's Python blocks run as written.

Every ```python block of README.md is listed in ``BLOCKS`` (a new block fails
``test_every_block_is_run`` until it gets a test). Blocks that need a trained agent or EDAR get
the toy ones the Python training block itself trains. The docs pages' blocks (SB3, latent SAC...) run in
``tests/test_docs_snippets.py``.
"""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
_has_mw = importlib.util.find_spec("metaworld") is not None

#: The first line of each block, in README order, and what runs it.
BLOCKS = {
    "from edar_rl.data.synthetic import write_synthetic_dataset": "test_training_from_python_block_runs",
    "from edar_rl.envs import MetaWorldEnv, LatentActionTransform": "test_intro_block_appends_both_transforms",
    "from edar_rl.agent import Agent": "test_agent_block_runs_on_the_trained_agent",
}


def _blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), re.S)


def _block(first_line: str) -> str:
    (code,) = [b for b in _blocks() if b.startswith(first_line)]
    return code


def _run(code: str, namespace: dict) -> dict:
    exec(compile(code, str(README), "exec"), namespace)  # noqa: S102 - the README's own code
    return namespace


def test_every_block_is_run():
    assert [b.splitlines()[0] for b in _blocks()] == list(BLOCKS)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """The namespace the training block leaves behind (run once, in a fresh folder)."""
    root = tmp_path_factory.mktemp("readme")
    mp = pytest.MonkeyPatch()
    mp.chdir(root)
    try:
        namespace = _run(_block(next(k for k, v in BLOCKS.items() if v == "test_training_from_python_block_runs")), {})
    finally:
        mp.undo()
    return root, namespace


def test_training_from_python_block_runs(trained, capfd):
    root, namespace = trained
    code = _block("from edar_rl.data.synthetic import write_synthetic_dataset")
    imports = {m.group(1).split(".")[0] for m in re.finditer(r"^(?:from|import) (\S+)", code, re.M)}
    assert imports == {"edar_rl"}, f"the README block must import edar_rl only, imports {imports}"
    agent = namespace["agent"]
    assert agent.edar is not None and agent.n_exec == 4 and agent.policy.interface == "latent"
    assert (root / "runs/py/edar/edar/model.safetensors").exists()
    assert (root / "runs/py/policy/agent/edar/config.json").exists()
    step, loss = namespace["read_scalars"](str(root / "runs/py/policy"))["train/loss"][-1]
    assert step == 20


@pytest.mark.metaworld
@pytest.mark.skipif(not _has_mw, reason="needs metaworld (pip install -e '.[metaworld]')")
def test_intro_block_appends_both_transforms(trained):
    from torchrl.envs import TransformedEnv
    from torchrl.envs.utils import check_env_specs

    from edar_rl.keys import LATENT_KEY, VISUAL_TOKENS_KEY
    from edar_rl.modules import EDAR, EDARConfig
    from edar_rl.vision import VisualTokens

    _, trained_ns = trained
    # a 16-step chunk EDAR (the block's comment) with the trained agent's action statistics
    cfg = EDARConfig.from_preset("cpu_tiny", action_dim=4, chunk_size=16, context_dim=8, num_context_tokens=2)
    edar = EDAR(cfg, metadata={"normalization": trained_ns["agent"].normalization.to_dict()})
    env = _run(_block("from edar_rl.envs import MetaWorldEnv, LatentActionTransform"), {"edar": edar})["env"]
    try:
        assert isinstance(env, TransformedEnv)
        # the policy acts in EDAR's latent space, the context is encoded last (once per chunk)
        assert LATENT_KEY in env.full_action_spec.keys(True, True)
        assert isinstance(env.transform[-1], VisualTokens)
        check_env_specs(env)
        rollout = env.rollout(2)  # random latents through the decoder
        assert rollout.get(("next", *VISUAL_TOKENS_KEY)).shape[0] == 2
    finally:
        env.close()


@pytest.mark.metaworld
@pytest.mark.skipif(not _has_mw, reason="needs metaworld (pip install -e '.[metaworld]')")
def test_agent_block_runs_on_the_trained_agent(trained, monkeypatch):
    root, namespace = trained
    monkeypatch.chdir(root)
    namespace["agent"].save_pretrained("runs/demo/policy_latent/agent")  # where `./run.sh demo` writes it
    out = _run(_block("from edar_rl.agent import Agent"), {})
    rollout = out["rollout"]
    assert 1 <= rollout.shape[0] <= 64
    assert out["agent"].metadata() == namespace["agent"].metadata()
    out["env"].close()
