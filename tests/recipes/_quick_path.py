"""What the LIBERO and CALVIN quick-path tests share: recorded actions, the CLI call, the two training stages."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def smooth_actions(rng: np.random.Generator, steps: int, scale: float = 0.5) -> np.ndarray:
    """``(steps, 7)`` delta actions: a low-pass random walk in [-scale, scale], the gripper open or closed."""
    noise = rng.uniform(-1, 1, (steps, 6))
    arm = np.zeros_like(noise)
    for t in range(steps):
        arm[t] = (0.8 * arm[t - 1] if t else 0) + 0.2 * noise[t]
    arm = scale * arm / max(1e-6, float(np.abs(arm).max()))
    gripper = np.where(np.cumsum(rng.uniform(-1, 1, steps)) > 0, 1.0, -1.0)
    return np.concatenate([arm, gripper[:, None]], 1)


def cli(*argv: str) -> None:
    from edar_rl.cli import main

    assert main(list(argv)) == 0, argv


def train_tiny_paper_agent(paper: str, data: Path, edar: Path, pol: Path, *, views: list[str], size: int):
    """``train-edar`` then ``train-policy`` with ``+paper=<paper>`` at ``cpu_tiny`` sizes; checks and returns the agent.

    The sizes chosen beside the paper recipe are the ones trained (the recipe's latent size and chunking stay),
    and the agent's views and image size come from the converted dataset.
    """
    from edar_rl.agent import Agent
    from edar_rl.modules import EDAR

    tiny = ["model=cpu_tiny", "logger.progress=false", "logger.tensorboard=false", "logger.log_every=2"]
    cli("train-edar", f"+paper={paper}", f"data.dir={data}", f"out_dir={edar}", "optim.steps=4", "optim.batch_size=8",
        *tiny)
    model = EDAR.from_pretrained(edar / "edar")
    # model=cpu_tiny beside +paper=... is the size trained; the paper's latent size stays
    assert model.config.preset == "cpu_tiny" and model.config.latent_dim == 7

    cli("train-policy", f"+paper={paper}", f"data.dir={data}", f"edar_dir={edar}/edar", f"out_dir={pol}",
        "policy=cpu_tiny", "policy_optim.steps=4", "policy_optim.batch_size=8", "policy.stats_samples=16", *tiny)
    agent = Agent.from_pretrained(pol / "agent")
    # the views and their size come from the converted dataset; the paper's chunking
    assert agent.context.kind == "images" and list(agent.context.camera_names) == views
    assert agent.context.image_size == size and (agent.chunk_size, agent.n_exec, agent.action_dim) == (16, 8, 7)
    assert agent.policy.backbone_config.hidden_dim == 32 and agent.edar.config.preset == "cpu_tiny"  # policy=cpu_tiny
    return agent
