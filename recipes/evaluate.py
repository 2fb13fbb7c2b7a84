"""Evaluate a trained agent on Meta-World under the official protocol, on parallel workers.

Command::

    edar-rl evaluate agent_dir=runs/policy/agent tasks=MT10 episodes_per_task=10 num_workers=2

Each episode ``i`` of a task uses the task's fixed goal ``i`` and seed ``seed + i`` whatever the
worker count; success at any step; per-task, per-difficulty-group and mean-of-groups success.
Writes ``out_dir/episodes.jsonl`` as episodes finish (a rerun resumes), ``results.json`` and
``results.md``; optional videos of ``video_episodes``.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from edar_rl.eval.metaworld import evaluate_metaworld
from edar_rl.pipeline import AgentEnvFactory, AgentPolicyFactory, load_agent_cached

from .utils import to_container

logger = logging.getLogger(__name__)


def main(cfg: DictConfig) -> dict[str, Any]:
    agent_dir = str(Path(cfg.agent_dir).resolve())
    # inference options of the run (not of the agent): bf16 autocast and torch.compile of sampling and decoding
    options = {"precision": str(cfg.get("precision", "fp32")), "compile": bool(cfg.get("compile", False))}
    agent = load_agent_cached(agent_dir, None, **options)  # fail here, not in a worker, if the folder is wrong
    tasks = to_container(cfg)["tasks"]
    horizon = int(cfg.max_episode_steps)
    summary = evaluate_metaworld(
        AgentEnvFactory(agent_dir, max_episode_steps=horizon, **options),
        policy_factory=AgentPolicyFactory(agent_dir, **options),
        tasks=tasks,
        episodes_per_task=int(cfg.episodes_per_task),
        seed=int(cfg.seed),
        # the rollout counts policy steps: one per executed chunk
        max_steps=math.ceil(horizon / agent.n_exec) + 1,
        num_workers=int(cfg.num_workers),
        out_dir=cfg.out_dir,
        overwrite=bool(cfg.get("overwrite", False)),
        video_episodes=[tuple(v) for v in to_container(cfg).get("video_episodes") or []],
        progress=bool(cfg.get("progress", True)),
    )
    return summary
