"""Meta-World through the EDAR encode -> decode path: replaying the scripted expert's chunks succeeds.

A small action-only EDAR is overfitted on the expert's chunks of the evaluated episodes; a
policy then emits, at every chunk boundary, the *encoding* of the expert's next chunk, and
:class:`~edar_rl.envs.transforms.LatentActionTransform` decodes and executes it. The evaluator
must report success on the episodes the expert itself solves.
"""

from __future__ import annotations

import importlib.util

import pytest
import torch
from tensordict import TensorDictBase
from torchrl.envs import TransformedEnv

from edar_rl.keys import LATENT_KEY

_has_mw = importlib.util.find_spec("metaworld") is not None

H, N_EXEC = 16, 8
TASKS = ["reach-v3", "button-press-topdown-v3"]


def _chunks(actions: torch.Tensor) -> torch.Tensor:
    """``(T, A)`` -> chunks starting every ``N_EXEC`` steps, padded with the last action."""
    pad = torch.cat([actions, actions[-1:].expand(H, -1)], 0)
    return torch.stack([pad[k : k + H] for k in range(0, actions.shape[0], N_EXEC)])


class ChunkReplayPolicy:
    """Emits ``edar.encode(normalise(expert chunk k))`` at its k-th call (reset per episode)."""

    def __init__(self, latents: torch.Tensor):
        self.latents = latents  # (num_chunks, K, d)
        self.k = 0

    def reset(self):
        self.k = 0

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        td.set(LATENT_KEY, self.latents[min(self.k, len(self.latents) - 1)].clone())
        self.k += 1
        return td


@pytest.mark.metaworld
@pytest.mark.skipif(not _has_mw, reason="needs metaworld (pip install edar-rl[metaworld])")
def test_edar_replay_succeeds_where_the_expert_does():
    from edar_rl.normalization import NormalizationStats
    from edar_rl.envs.transforms import LatentActionTransform
    from edar_rl.eval.metaworld import MetaWorldEnvFactory, evaluate_metaworld, expert_policy_factory
    from edar_rl.modules import EDAR, EDARConfig

    torch.manual_seed(0)
    # One intra-op thread: on the shared 2-core machine, two threads made each step ~10x slower.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        _run_replay_check(EDAR, EDARConfig, LatentActionTransform, NormalizationStats, MetaWorldEnvFactory,
                          evaluate_metaworld, expert_policy_factory)
    finally:
        torch.set_num_threads(threads)


def _run_replay_check(EDAR, EDARConfig, LatentActionTransform, NormalizationStats, MetaWorldEnvFactory,
                      evaluate_metaworld, expert_policy_factory):
    expert = evaluate_metaworld(MetaWorldEnvFactory(render=False), policy_factory=expert_policy_factory,
                                tasks=TASKS, episodes_per_task=1, num_workers=0)
    # The expert's actions, recorded by re-running its (deterministic) episodes.
    actions = {}
    for task in TASKS:
        env = MetaWorldEnvFactory(render=False)(task, 0, 0)
        ro = env.rollout(500, expert_policy_factory(task), break_when_any_done=True)
        actions[task] = ro["action"].float()
        env.close()
    chunks = {t: _chunks(a) for t, a in actions.items()}
    stats = NormalizationStats.from_data(action=torch.cat(list(actions.values())))
    cfg = EDARConfig.from_preset("cpu_tiny", variant="action_only", action_dim=4, chunk_size=H,
                                 context_dim=1, num_context_tokens=1)  # no context in this variant
    edar = EDAR(cfg, metadata={"normalization": stats.to_dict()})
    data = stats.normalize_action(torch.cat(list(chunks.values())))
    opt = torch.optim.Adam(edar.parameters(), lr=5e-3)
    for _ in range(300):  # overfit: the replay only needs these chunks reconstructed
        loss = torch.nn.functional.mse_loss(edar.decode_actions(edar.encode(data)), data)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 5e-3
    edar.eval()
    with torch.no_grad():
        latents = {t: edar.encode(stats.normalize_action(c)) for t, c in chunks.items()}

    replay = evaluate_metaworld(
        MetaWorldEnvFactory(render=False, transforms=lambda env: TransformedEnv(env, LatentActionTransform(edar, n_exec=N_EXEC))),
        policy_factory=lambda task: ChunkReplayPolicy(latents[task]),
        tasks=TASKS, episodes_per_task=1, num_workers=0,
    )
    for e, r in zip(expert["episodes"], replay["episodes"]):
        assert e["task"] == r["task"]
        if e["success"]:
            assert r["success"], (e, r)
            # One policy step per executed chunk; the env steps are counted inside the chunks.
            assert r["length"] <= -(-e["env_steps"] // N_EXEC) + 2
            assert r["env_steps"] >= r["length"]
    assert any(e["success"] for e in expert["episodes"])
