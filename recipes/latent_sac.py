"""Online RL in EDAR's latent space: SAC steering the frozen flow policy (DSRL), ``edar-rl finetune method=latent_sac``.

Command::

    edar-rl finetune method=latent_sac agent_dir=runs/policy/agent out_dir=runs/ft_lsac "latent_sac.tasks=[reach-v3]"
    edar-rl finetune method=latent_sac latent_sac.action_space=latent ...   # a bounded residual on Z instead
    edar-rl finetune --config finetune_toy method=latent_sac agent_dir=... out_dir=...

Per task of ``latent_sac.tasks``, in turn, :func:`edar_rl.finetune.latent_sac.train_metaworld_sac`
trains a SAC actor whose action is the flow policy's initial noise ``z_0`` (``action_space=noise``)
or a residual on its deterministic latent (``action_space=latent``); the policy and EDAR stay frozen.
One RL step is one executed chunk, the reward the task reward summed over it plus a success bonus,
success ends the episode. Training uses goals ``latent_sac.episode_offset, ...``; the starting and the
steered policy are evaluated on goals ``0 .. eval.episodes_per_task - 1`` (seeds ``eval.seed + i``,
deterministic) at env step 0 and every ``latent_sac.eval_every`` env steps.

Writes ``out_dir/<task>/`` (``checkpoint/``: networks, optimiser, RNG and replay buffer, so a killed
run resumes exactly; ``logs/`` TorchRL CSV (``train/``, ``eval/``), optional ``tensorboard/``;
``eval_curve.csv``: success against env steps; ``actor/``: the steering actor, safetensors + JSON),
``out_dir/summary.json`` and ``out_dir/results.md``.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from edar_rl.agent import Agent
from edar_rl.checkpoint import atomic_write_json
from edar_rl.errors import UserFileNotFoundError
from edar_rl.finetune.latent_sac import train_metaworld_sac

logger = logging.getLogger(__name__)


def main(cfg: DictConfig) -> dict[str, Any]:
    torch.manual_seed(int(cfg.seed))
    agent_dir = Path(cfg.agent_dir)
    if not agent_dir.exists():
        raise UserFileNotFoundError(f"agent_dir={agent_dir} does not exist",
                                    hint="pass the `agent` folder of train-policy")
    device = cfg.get("device", "auto")
    agent = Agent.from_pretrained(agent_dir, device=device)
    c = OmegaConf.to_container(cfg.latent_sac, resolve=True)
    ev = cfg.eval
    out_dir = Path(cfg.out_dir)
    per_task: dict[str, Any] = {}
    for task in c.pop("tasks"):
        summary = train_metaworld_sac(
            task, out_dir=out_dir / task, agent=agent, eval_episodes=int(ev.episodes_per_task),
            eval_seed=int(ev.seed), max_episode_steps=int(ev.max_episode_steps), seed=int(cfg.seed),
            tensorboard=bool(cfg.logger.get("tensorboard", False)), device=device, **c,
        )
        per_task[task] = summary
        logger.info("%s: success %.2f -> %.2f in %d env steps", task, summary["start"]["success_rate"],
                    summary["final"]["success_rate"], summary["env_steps"])
    result = {"method": "latent_sac", "agent_dir": str(agent_dir.resolve()), "settings": c, "per_task": per_task}
    atomic_write_json(out_dir / "summary.json", result)
    (out_dir / "results.md").write_text(results_markdown(result))
    return result


def results_markdown(result: dict[str, Any]) -> str:
    """Starting vs steered success per task (same evaluation episodes)."""
    lines = [f"# finetune (latent_sac, action space: {result['settings'].get('action_space', 'noise')})", "",
             "| task | start | steered | env steps | wall (s) |", "|---|---:|---:|---:|---:|"]
    for task, s in result["per_task"].items():
        lines.append(f"| {task} | {100 * s['start']['success_rate']:.0f}% | {100 * s['final']['success_rate']:.0f}% "
                     f"| {s['env_steps']} | {s['wall_s']:.0f} |")
    return "\n".join(lines) + "\n"
