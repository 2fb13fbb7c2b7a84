"""Fine-tune a trained agent from its own rollouts: self-imitation or advantage-weighted flow matching.

Command::

    edar-rl finetune agent_dir=runs/policy/agent data.dir=data/metaworld out_dir=runs/finetune
    edar-rl finetune agent_dir=... data.dir=... out_dir=... method=awr          # the RL option
    edar-rl finetune agent_dir=... out_dir=... method=latent_sac                # online SAC in latent space
    edar-rl finetune --config finetune_toy agent_dir=... data.dir=... out_dir=...

Steps (each resumable: a rerun on the same ``out_dir`` continues):

1. roll the agent out through its env (``LatentActionTransform``) with a TorchRL
   ``Collector`` under ``ExplorationType.RANDOM`` into an on-disk replay buffer
   (``out_dir/rollouts``, or an existing buffer at ``rollouts.dir``), on goals
   ``rollouts.episode_offset, ...``, apart from the evaluation goals ``0, 1, ...``;
2. fine-tune the flow policy (EDAR stays frozen, the policy's target statistics fixed) on
   batches mixing rollouts and demonstrations (``demo_ratio`` of each batch):

   * ``method=self_imitation``: flow matching onto the latents of *successful* rollout
     episodes only;
   * ``method=awr``: advantage-weighted flow matching on all rollouts with a state-value
     critic trained on TorchRL TD(0) targets (``awr.critic_warmup`` critic-only steps first);

3. write ``out_dir/agent`` (the :meth:`~edar_rl.agent.Agent.save_pretrained` format),
   ``metrics/`` (TorchRL CSV logs) and ``summary.json``; with ``eval.enabled`` both the starting and the
   fine-tuned agent are evaluated on the same episodes (deterministic sampling) and the
   table goes to ``out_dir/results.md``.

``method=latent_sac`` is online RL instead (:mod:`edar_rl.recipes.latent_sac`): SAC steers the frozen
flow policy through its initial noise (DSRL), the policy's weights untouched; see ``latent_sac:``.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from edar_rl.agent import Agent
from edar_rl.errors import ConfigError, UserFileNotFoundError
from edar_rl.finetune import AWROptions, collect_rollouts, finetune_from_rollouts, load_rollout_buffer
from edar_rl.trainer import seed_everything

from .utils import logger_kwargs, to_container, write_json

logger = logging.getLogger(__name__)

_METHODS = ("self_imitation", "awr", "latent_sac")


def _rollouts(cfg: DictConfig, agent: Agent, out_dir: Path):
    r = cfg.rollouts
    rollout_dir = Path(r.dir) if r.get("dir") else out_dir / "rollouts"
    if r.get("dir") and not bool(r.get("collect", True)):
        return load_rollout_buffer(rollout_dir)
    return collect_rollouts(
        agent,
        list(to_container(r)["tasks"]),
        episodes_per_task=int(r.episodes_per_task),
        out_dir=rollout_dir,
        max_episode_steps=int(r.max_episode_steps),
        seed=int(r.seed),
        episode_offset=int(r.episode_offset),
        exploration=str(r.exploration),
    )


def _evaluate(cfg: DictConfig, agent_dir: Path, out_dir: Path) -> dict[str, Any]:
    from . import evaluate

    ev = {**to_container(cfg.eval), "agent_dir": str(agent_dir), "out_dir": str(out_dir),
          "device": cfg.get("device", "auto")}
    ev.pop("enabled", None)
    summary = evaluate.main(OmegaConf.create(ev))
    return {k: v for k, v in summary.items() if k != "episodes"}


def main(cfg: DictConfig) -> dict[str, Any]:
    seed_everything(int(cfg.seed))
    method = str(cfg.method)
    if method not in _METHODS:
        raise ConfigError(f"method must be one of {_METHODS}, got {method!r}", hint="pass one of them", key="method")
    if method == "latent_sac":
        from .latent_sac import main as latent_sac_main

        return latent_sac_main(cfg)
    out_dir = Path(cfg.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    agent_dir = Path(cfg.agent_dir)
    if not agent_dir.exists():
        raise UserFileNotFoundError(f"agent_dir={agent_dir} does not exist",
                                    hint="pass the `agent` folder of train-policy")
    if float(cfg.demo_ratio) > 0 and not cfg.data.get("dir"):
        raise ConfigError("demo_ratio > 0 needs data.dir=", hint="pass the demonstrations the agent was trained on, "
                          "or demo_ratio=0", key="data.dir")
    agent = Agent.from_pretrained(agent_dir, device=cfg.get("device", "auto"))
    buffer, manifest = _rollouts(cfg, agent, out_dir)
    o = cfg.optim
    summary = finetune_from_rollouts(
        agent, buffer[:], manifest, method=method, out_dir=out_dir,
        data_dir=cfg.data.get("dir") or None, seed=int(cfg.seed), demo_ratio=float(cfg.demo_ratio),
        steps=int(o.steps), batch_size=int(o.batch_size), lr=float(o.lr), final_lr=float(o.final_lr),
        critic_lr=float(o.critic_lr), betas=tuple(o.betas), weight_decay=float(o.weight_decay),
        awr=AWROptions(**to_container(cfg.awr)), source_dir=agent_dir, **logger_kwargs(cfg.logger),
        device=agent.device,
    )
    if bool(cfg.eval.get("enabled", False)):
        summary["eval"] = {
            "start": _evaluate(cfg, agent_dir, out_dir / "eval_start"),
            "finetuned": _evaluate(cfg, Path(summary["agent_dir"]), out_dir / "eval_finetuned"),
        }
        (out_dir / "results.md").write_text(results_markdown(summary, list(to_container(cfg.eval)["tasks"])))
    write_json(out_dir / "summary.json", summary)
    return summary


def results_markdown(summary: dict[str, Any], tasks: list[str]) -> str:
    """Starting vs fine-tuned success per task (same evaluation episodes)."""
    lines = [f"# finetune ({summary['method']})", "", "| agent | " + " | ".join(tasks) + " | mean |",
             "|---|" + "---:|" * (len(tasks) + 1)]
    for name in ("start", "finetuned"):
        per_task = summary["eval"][name]["per_task"]
        rates = [per_task[t]["success_rate"] for t in tasks]
        lines.append(f"| {name} | " + " | ".join(f"{100 * r:.0f}%" for r in rates)
                     + f" | {100 * sum(rates) / len(rates):.1f}% |")
    return "\n".join(lines) + "\n"
