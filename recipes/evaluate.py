"""Evaluate a trained agent on Meta-World under the official protocol, on parallel workers.

Command::

    edar-rl evaluate agent_dir=runs/policy/agent tasks=MT10 episodes_per_task=10 num_workers=2
    edar-rl evaluate agent_dir=... video_episodes=2                       # film episodes 0, 1 of each task
    edar-rl evaluate agent_dir=... "video_episodes=[[reach-v3,4]]"        # or chosen (task, episode) pairs
    edar-rl evaluate agent_dir=... backend=ray num_workers=16 ray_address=auto   # on a Ray cluster
    edar-rl evaluate agent_dir=... device=cpu                             # policies on the CPU (auto: the GPU, shared by the workers)
    edar-rl evaluate benchmark=libero agent_dir=... "libero.suites=[libero_spatial]" "libero.task_ids=[0]"
    edar-rl evaluate benchmark=calvin agent_dir=... calvin.dataset_dir=task_D_D calvin.num_chains=10

Each episode ``i`` of a task uses the task's fixed goal ``i`` and seed ``seed + i`` whatever the
worker count or backend; success at any step; per-task, per-difficulty-group and mean-of-groups
success. Writes ``out_dir/episodes.jsonl`` as episodes finish (a rerun resumes), ``results.json``
and ``results.md``; one MP4 per filmed episode in ``out_dir/videos/`` (one frame per executed
chunk: what the policy saw; a video that cannot be written is reported in the episode's record,
whose result stands).
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from edar_rl.agent import AgentEnvFactory, AgentPolicyFactory, load_agent_cached
from edar_rl.compilation import CompileMode, check_compile
from edar_rl.devices import check_device_name
from edar_rl.errors import ConfigError, UserFileNotFoundError
from edar_rl.eval.metaworld import evaluate_metaworld

from .utils import to_container

logger = logging.getLogger(__name__)


def video_episodes(value: Any, tasks: list[str], episodes_per_task: int) -> list[tuple[str, int]]:
    """The ``(task, episode_index)`` pairs ``video_episodes=`` names.

    Args:
        value: ``N`` (episodes ``0 .. N-1`` of every task), a list of ``[task, index]`` pairs, or
            nothing.
        tasks: the evaluated task names.
        episodes_per_task: episodes per task.

    Returns:
        The pairs, in order.

    Raises:
        ConfigError: a pair names a task or an episode the run does not evaluate.
    """
    if value is None or value == [] or value == 0:
        return []
    if isinstance(value, int) and not isinstance(value, bool):
        if value < 0:
            raise ConfigError(f"video_episodes={value} is out of range",
                              hint="pass a count >= 0 or a list of [task, episode_index] pairs", key="video_episodes")
        return [(t, i) for t in tasks for i in range(min(value, episodes_per_task))]
    pairs = []
    for item in value:
        if not (isinstance(item, (list, tuple)) and len(item) == 2 and item[0] in tasks
                and isinstance(item[1], int) and 0 <= item[1] < episodes_per_task):
            raise ConfigError(
                f"video_episodes entry {item!r} is not an evaluated episode",
                hint=f"write [task, episode_index] with a task of {tasks} and an index below "
                f"episodes_per_task={episodes_per_task}, or video_episodes=N for the first N of each task",
                key="video_episodes")
        pairs.append((str(item[0]), int(item[1])))
    return pairs


def compile_option(value: Any) -> CompileMode:
    """The ``compile`` option of a run (:func:`edar_rl.compilation.check_compile`), as a config error if wrong."""
    try:
        return check_compile(value)
    except ValueError:
        raise ConfigError(f"compile={value!r} is not a compile option",
                          hint="write compile=false, compile=true (torch.compile: seconds to compile with its cache "
                               "warm) or compile=aot (ahead of time, AOTInductor: ~60 s per evaluation worker, then "
                               "the fastest decode; for long evaluations)", key="compile") from None


def main(cfg: DictConfig) -> dict[str, Any]:
    agent_dir = str(Path(cfg.agent_dir).resolve())
    if not Path(agent_dir).is_dir():
        raise UserFileNotFoundError(f"agent_dir={cfg.agent_dir} does not exist",
                                    hint="pass the `agent` folder of train-policy (or of a finetune run)")
    benchmark = str(cfg.get("benchmark", "metaworld"))
    _require_simulator(benchmark)
    # inference options of the run (not of the agent): bf16 autocast and compilation of sampling and decoding,
    # and where the workers' policies run (the simulators stay on the CPU)
    options = {"precision": str(cfg.get("precision", "fp32")), "compile": compile_option(cfg.get("compile", False)),
               "device": check_device_name(cfg.get("device", "auto"))}
    # fail here, not in a worker, if the folder (or the device) is wrong
    agent = load_agent_cached(agent_dir, None, **options)
    if benchmark in ("libero", "calvin"):
        return _evaluate_other(benchmark, cfg, agent, agent_dir, options)
    from edar_rl.envs.libs.metaworld_tasks import resolve_tasks

    c = to_container(cfg)
    tasks = list(resolve_tasks(c["tasks"]))
    horizon = int(cfg.max_episode_steps)
    film = video_episodes(c.get("video_episodes"), tasks, int(cfg.episodes_per_task))
    summary = evaluate_metaworld(
        AgentEnvFactory(agent_dir, max_episode_steps=horizon, film=frozenset(film), **options),
        policy_factory=AgentPolicyFactory(agent_dir, **options),
        tasks=tasks,
        episodes_per_task=int(cfg.episodes_per_task),
        seed=int(cfg.seed),
        # the rollout counts policy steps: one per executed chunk
        max_steps=math.ceil(horizon / agent.n_exec) + 1,
        num_workers=int(cfg.num_workers),
        out_dir=cfg.out_dir,
        overwrite=bool(cfg.get("overwrite", False)),
        video_episodes=film,
        progress=bool(cfg.get("progress", True)),
        backend=str(cfg.get("backend", "process")),
        ray_address=cfg.get("ray_address"),
    )
    for rec in summary["episodes"]:
        if "video" in rec:
            logger.info("video of %s episode %d: %s", rec["task"], rec["episode_index"], rec["video"])
        elif "video_error" in rec:
            logger.warning("no video of %s episode %d: %s", rec["task"], rec["episode_index"], rec["video_error"])
    return summary


def _require_simulator(benchmark: str) -> None:
    """Refuse a benchmark whose simulator is not installed here, before any work, with its install line."""
    if benchmark not in ("metaworld", "libero", "calvin"):
        raise ConfigError(f"benchmark={benchmark!r} is not one of ['metaworld', 'libero', 'calvin']", key="benchmark",
                          hint="pass benchmark=metaworld, benchmark=libero or benchmark=calvin")
    if benchmark == "libero":
        from edar_rl.envs.libs.libero import LIBERO_INSTALL, _has_libero

        if not _has_libero:
            raise ConfigError("benchmark=libero needs LIBERO, which is not installed in this environment",
                              hint=f"install it into {LIBERO_INSTALL}", key="benchmark")
    if benchmark == "calvin":
        from edar_rl.envs.libs.calvin import CALVIN_INSTALL, _has_calvin

        if not _has_calvin:
            raise ConfigError("benchmark=calvin needs calvin_env, which is not installed in this environment",
                              hint=f"install it {CALVIN_INSTALL}", key="benchmark")


def _evaluate_other(benchmark: str, cfg: DictConfig, agent, agent_dir: str, options: dict[str, Any]) -> dict[str, Any]:
    """LIBERO's suites or CALVIN's chains under their protocols (config sections ``libero`` / ``calvin``)."""
    from edar_rl.envs.cameras import check_views

    c = to_container(cfg)
    run = {"num_workers": int(cfg.num_workers), "out_dir": cfg.out_dir, "overwrite": bool(cfg.get("overwrite", False)),
           "progress": bool(cfg.get("progress", True)), "backend": str(cfg.get("backend", "process")),
           "ray_address": cfg.get("ray_address")}
    policy_factory = AgentPolicyFactory(agent_dir, **options)
    if benchmark == "libero":
        from edar_rl.eval.libero import evaluate_libero

        # before the first episode: a view no LIBERO camera renders, or a simulator state other than LIBERO's
        # privileged observation, would fail every episode in its worker
        agent.check_libero_context(where=f"the agent {agent_dir}")
        lib = c.get("libero") or {}
        return evaluate_libero(
            AgentEnvFactory(agent_dir, benchmark="libero", max_episode_steps=lib.get("max_episode_steps"), **options),
            policy_factory=policy_factory, suites=list(lib.get("suites") or []),
            num_init_states=int(lib.get("num_init_states", 50)),
            task_ids=None if lib.get("task_ids") is None else [int(i) for i in lib["task_ids"]],
            seed=int(cfg.seed), **run,
        )
    from edar_rl.envs.libs.calvin import CALVIN_MAX_SUBTASK_STEPS, calvin_env_config
    from edar_rl.eval.calvin import evaluate_calvin

    cal = c.get("calvin") or {}
    if agent.context.kind == "images":
        check_views("calvin", agent.context.camera_names, where=f"the agent {agent_dir}")
    env_kwargs: tuple = ()
    if cal.get("dataset_dir"):
        path = calvin_env_config(cal["dataset_dir"])
        if path is None:
            raise UserFileNotFoundError(
                f"calvin.dataset_dir={cal['dataset_dir']} holds no validation/.hydra/merged_config.yaml",
                hint="pass the CALVIN dataset folder (task_D_D, the one with training/ and validation/), or "
                "leave calvin.dataset_dir unset for calvin_env's default config")
        env_kwargs = (("env_config", str(path)),)
    return evaluate_calvin(
        AgentEnvFactory(agent_dir, benchmark="calvin", env_kwargs=env_kwargs, **options),
        policy_factory=policy_factory, num_chains=int(cal.get("num_chains", 1000)), seed=int(cfg.seed),
        # a policy step executes n_exec actions: the 360 simulator steps of a subtask
        max_steps=math.ceil(CALVIN_MAX_SUBTASK_STEPS / agent.n_exec) + 1, **run,
    )
