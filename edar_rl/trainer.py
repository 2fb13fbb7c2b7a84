"""Training from Python: the loop both stages share, and stage 1 / stage 2 / the MLP peer as functions.

:class:`Trainer` is the offline loop (sample a batch, ``update``, log, checkpoint) with
resume, DDP/FSDP state, periodic evaluation and TorchRL's loggers
(:class:`~torchrl.record.loggers.CSVLogger`, :class:`~torchrl.record.loggers.TensorboardLogger`,
or any :class:`~torchrl.record.loggers.Logger` passed in). TorchRL's own
:class:`~torchrl.trainers.Trainer` is built around a data collector; stage 1 and stage 2
sample a fixed demonstration dataset, so the loop here is the one TorchRL's offline
``sota-implementations`` write by hand, kept in one place.

:func:`train_edar`, :func:`train_policy` and :func:`train_mlp` are the recipes' training
steps with typed keyword arguments: the ``edar-rl`` commands only turn their config into
these arguments. Stage 1 and stage 2 from Python::

    from edar_rl.agent import Agent
    from edar_rl.context import ContextSpec
    from edar_rl.data.training_batches import context_shape, make_chunk_dataset
    from edar_rl.modules import EDAR, EDARConfig
    from edar_rl.trainer import seed_everything, train_edar, train_policy

    seed_everything(0)
    spec = ContextSpec(kind="sim_state")
    ds = make_chunk_dataset("data/demo", spec, chunk_size=16, seed=0)
    n, d = context_shape(ds, spec)
    edar = EDAR(EDARConfig.from_preset("cpu_small", action_dim=ds.action_dim, chunk_size=16,
                                       context_dim=d, num_context_tokens=n))
    train_edar(edar, ds, context=spec, out_dir="runs/edar", steps=1500)
    summary = train_policy(ds, context=spec, edar=edar, out_dir="runs/policy", steps=2500)
    agent = Agent.from_pretrained(summary["agent_dir"])  # edar_rl.agent.Agent: agent.wrap_env(env)

Metrics go to ``out_dir/metrics/scalars/<name>.csv`` (TorchRL's CSV layout: one
``step,value`` file per scalar, e.g. ``metrics/scalars/train/loss.csv``; :func:`read_scalars`
reads them back) and, with ``tensorboard=True``, to ``out_dir/tensorboard``.
"""

from __future__ import annotations

import logging
import random
import shutil
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import torch
from torch import nn
from torchrl.record.loggers import CSVLogger, Logger, TensorboardLogger

from edar_rl import keys as K
from edar_rl.compilation import TrainingCompile, maybe_compile, resolve_training_compile
from edar_rl.devices import DeviceLike, fused_optimizer, prepare_device, resolve_device, to_device
from edar_rl.precision import PrecisionOption, autocast, module_device, resolve_precision

if TYPE_CHECKING:  # typing only: the stage functions import their pieces when called
    from tensordict import TensorDictBase

    from edar_rl.agent import Agent
    from edar_rl.context import ContextSpec
    from edar_rl.data.chunks import ChunkDataset
    from edar_rl.data.training_batches import TargetBuilder
    from edar_rl.distributed import DistributedContext
    from edar_rl.modules import EDAR

__all__ = [
    "METRICS_DIR",
    "TENSORBOARD_DIR",
    "LAST_ITERATE_AGENT",
    "seed_everything",
    "make_loggers",
    "read_scalars",
    "Trainer",
    "adamw_cosine",
    "MetaWorldPeriodicEval",
    "train_edar",
    "train_policy",
    "train_mlp",
]

logger = logging.getLogger(__name__)

#: ``CSVLogger`` experiment folder inside a run's ``out_dir`` (scalars under ``METRICS_DIR/scalars``).
METRICS_DIR = "metrics"
#: ``TensorboardLogger`` experiment folder inside a run's ``out_dir``.
TENSORBOARD_DIR = "tensorboard"
#: With ``ema_decay``, the run's last iterate is saved as an agent here beside ``agent`` (the average).
LAST_ITERATE_AGENT = "agent_last_iterate"

_DEFAULT_INSTRUCTION = {"kind": "hashed", "dim": 64}

#: How stage 2 fits its target statistics (``train_policy(target_statistics=)``).
TargetStatistics = Literal["per_dimension", "per_coordinate"]
_TARGET_STATISTICS = ("per_dimension", "per_coordinate")


def seed_everything(seed: int) -> None:
    """Seed Python's, NumPy's and torch's global generators (call before building models)."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def make_loggers(out_dir: str | Path, *, tensorboard: bool = False, resume: bool = False) -> list[Logger]:
    """TorchRL loggers writing into ``out_dir``: CSV always, TensorBoard when asked.

    Args:
        out_dir: the run folder.
        tensorboard: also log to ``out_dir/tensorboard``.
        resume: keep the CSV rows of an earlier run (a resumed run appends); otherwise they are removed.

    Returns:
        ``[CSVLogger]`` or ``[CSVLogger, TensorboardLogger]``.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if not resume and (out_dir / METRICS_DIR).exists():
        shutil.rmtree(out_dir / METRICS_DIR)  # CSVLogger appends: a fresh run must not inherit old rows
    loggers: list[Logger] = [CSVLogger(exp_name=METRICS_DIR, log_dir=str(out_dir))]
    if tensorboard:
        loggers.append(TensorboardLogger(exp_name=TENSORBOARD_DIR, log_dir=str(out_dir)))
    return loggers


def read_scalars(out_dir: str | Path) -> dict[str, list[tuple[int, float]]]:
    """The scalars a run's :class:`~torchrl.record.loggers.CSVLogger` wrote, ``{name: [(step, value), ...]}``.

    Args:
        out_dir: the run folder (the ``out_dir`` of :class:`Trainer`).

    Raises:
        FileNotFoundError: ``out_dir`` holds no ``metrics/scalars`` folder.
    """
    root = Path(out_dir) / METRICS_DIR / "scalars"
    if not root.is_dir():
        raise FileNotFoundError(f"No metrics in {out_dir}: expected {root} (written by Trainer's CSVLogger).")
    out: dict[str, list[tuple[int, float]]] = {}
    for path in sorted(root.rglob("*.csv")):
        rows = [line.split(",") for line in path.read_text().splitlines() if line]
        out[path.relative_to(root).with_suffix("").as_posix()] = [(int(s), float(v)) for s, v in rows]
    return out


def _tensors(module: nn.Module):
    yield from module.parameters()
    yield from module.buffers()


class _Snapshot:
    """A state dict already gathered, behind the ``state_dict()`` that ``save_training_state`` calls."""

    def __init__(self, state: dict[str, Any]) -> None:
        self._state = state

    def state_dict(self) -> dict[str, Any]:
        return self._state


class Trainer:
    """The offline training loop: resume, ``update`` closure, metrics, periodic state and evaluation.

    Resumes from ``out_dir/training_state`` when it exists (model, optimiser, scheduler,
    step and RNG, so the run continues identically), logs ``train/*``, ``train/lr`` and
    ``time/seconds`` every ``log_every`` steps and at the last, and writes the resumable
    state every ``checkpoint_every`` steps and at the end.

    With ``distributed`` (an :class:`edar_rl.distributed.DistributedContext` of a torchrun job)
    ``loss_fn`` is the DDP/FSDP-wrapped loss, metrics are averaged over ranks, only rank 0 writes
    the state (the unwrapped model's full state dict), metrics and the progress bar, and every
    rank's generators are saved so that a resumed job continues identically (``seed`` re-seeds a
    rank that has none).

    Args:
        model: the module being trained (its full state is checkpointed).
        loss_fn: ``batch -> {"loss_*": scalar, ...}`` (a TorchRL ``LossModule`` or any callable
            returning a mapping); the ``loss_*`` entries are summed, every entry is logged.
        optimizer: built on ``model``'s parameters (after any DDP/FSDP wrapping).
        next_batch: ``() -> batch``, drawing from ``generators`` so a resume replays the stream.
        steps: total optimisation steps (a resumed run stops at the same step).
        out_dir: the run folder (``training_state/``, ``metrics/``, ``tensorboard/``).
        scheduler: stepped once per step; ``None`` keeps the learning rate.
        generators: named random generators saved in the training state (e.g. ``{"data": gen}``).
        grad_clip: max gradient norm over ``model``'s parameters (``None``: no clipping).
        log_every: steps between metric rows.
        checkpoint_every: steps between resumable states.
        loggers: TorchRL loggers of the main rank; default :func:`make_loggers` (CSV, plus
            TensorBoard with ``tensorboard``), fresh unless the run resumes.
        tensorboard: with the default loggers, also log to TensorBoard.
        progress: show a progress bar on the main rank.
        desc: the progress bar's and the log's name of the run.
        distributed: the job's context (default: one process).
        seed: the run's seed (re-seeds a resumed rank whose generators were not saved).
        periodic_eval: ``step -> {name: value}``, run every ``eval_every`` steps on the main rank
            with ``model`` in eval mode (restored to train mode after), logged under ``eval/``.
        eval_every: steps between periodic evaluations (0: none).
        precision: ``"fp32"`` (default) or ``"bf16"``: the loss's forward runs under bf16 autocast
            (:mod:`edar_rl.precision`); weights, gradients, optimiser state and the summed loss stay fp32.
            ``"auto"``: bf16 on a CUDA device, fp32 elsewhere (:func:`~edar_rl.precision.resolve_precision`).
        compile: compile the loss's forward and backward with ``torch.compile`` on the first step
            (:mod:`edar_rl.compilation`; eager if the compiler is unavailable). Costs one compilation
            per batch shape (about 20 s to 2 min on 2 cores) before it pays. ``"auto"``: compile on
            CUDA only (:func:`~edar_rl.compilation.resolve_training_compile`).
        device: where the steps run (:func:`~edar_rl.devices.resolve_device`): ``model`` (and
            ``loss_fn`` when it is a module) move there before the first step, and every batch
            ``next_batch`` returns (a tensor or TensorDict) is copied there from pinned memory, without
            blocking (:func:`~edar_rl.devices.to_device`). ``None`` (default): wherever ``model`` is.
            Under DDP/FSDP the wrapping put the model on its rank's device already.
        ema_decay: keep an exponential moving average of ``model``'s weights (:mod:`edar_rl.ema`: this cap
            on the decay, with Diffusion Policy's warm-up), updated after every optimiser step, saved in the
            resumable state and used by ``periodic_eval``; :attr:`trained_model` is the copy to save.
            ``None`` (default): no average. Not with FSDP (the average would be of one rank's shard).

    Examples:
        >>> model = torch.nn.Linear(3, 1)
        >>> optim = torch.optim.SGD(model.parameters(), lr=0.1)
        >>> x = torch.randn(8, 3)
        >>> loss = lambda batch: {"loss_mse": model(batch).pow(2).mean()}
        >>> last = Trainer(model=model, loss_fn=loss, optimizer=optim, next_batch=lambda: x, steps=4,
        ...                out_dir=tmp_path / "run", progress=False).train()  # doctest: +SKIP
        >>> sorted(last)  # doctest: +SKIP
        ['time/seconds', 'train/loss', 'train/loss_mse', 'train/lr']
    """

    def __init__(
        self,
        *,
        model: nn.Module,
        loss_fn: Callable[[Any], Mapping[str, torch.Tensor]],
        optimizer: torch.optim.Optimizer,
        next_batch: Callable[[], Any],
        steps: int,
        out_dir: str | Path,
        scheduler: torch.optim.lr_scheduler.LRScheduler | None = None,
        generators: dict[str, torch.Generator] | None = None,
        grad_clip: float | None = None,
        log_every: int = 50,
        checkpoint_every: int = 500,
        loggers: Sequence[Logger] | None = None,
        tensorboard: bool = False,
        progress: bool = True,
        desc: str = "train",
        distributed: DistributedContext | None = None,
        seed: int = 0,
        periodic_eval: Callable[[int], Mapping[str, float]] | None = None,
        eval_every: int = 0,
        precision: PrecisionOption = "fp32",
        compile: TrainingCompile = False,
        device: DeviceLike = None,
        ema_decay: float | None = None,
    ) -> None:
        if steps < 0:
            raise ValueError(f"steps must be >= 0, got {steps}.")
        if log_every < 1 or checkpoint_every < 1:
            raise ValueError(f"log_every and checkpoint_every must be >= 1, got {log_every} and {checkpoint_every}.")
        if ema_decay is not None and distributed is not None and distributed.strategy == "fsdp":
            raise ValueError("ema_decay is not supported with distributed=fsdp (each rank holds a shard of the "
                             "weights); use distributed=ddp or one process, or leave ema_decay unset.")
        self.model, self.loss_fn, self.optimizer, self.scheduler = model, loss_fn, optimizer, scheduler
        self.next_batch, self.steps, self.out_dir = next_batch, int(steps), Path(out_dir)
        self.generators = dict(generators or {})
        self.grad_clip = grad_clip
        self.log_every, self.checkpoint_every = int(log_every), int(checkpoint_every)
        self.loggers, self.tensorboard, self.progress, self.desc = loggers, bool(tensorboard), bool(progress), desc
        self.distributed, self.seed = distributed, int(seed)
        self.periodic_eval, self.eval_every = periodic_eval, int(eval_every)
        if device is not None and not (distributed is not None and distributed.is_distributed):
            target = prepare_device(resolve_device(device))
            for module in (model, loss_fn):
                # only what is elsewhere: a TorchRL loss moved across devices re-creates its functional
                # parameter copies, which would then no longer be the model's
                if isinstance(module, nn.Module) and any(t.device != target for t in _tensors(module)):
                    module.to(target)
        #: where the steps run (the model's device); batches are moved here
        self.device = module_device(model)
        self.precision = resolve_precision(precision, self.device)
        self.compile = resolve_training_compile(compile, self.device)
        self._forward = maybe_compile(self.loss_fn, enabled=self.compile)
        #: the weight average (:func:`edar_rl.ema.make_ema`), ``None`` without ``ema_decay``
        self.ema = None
        if ema_decay is not None:
            from edar_rl.ema import make_ema

            self.ema = make_ema(model, ema_decay)

    @property
    def trained_model(self) -> nn.Module:
        """What the run produces: the weight average's copy with ``ema_decay``, else ``model`` itself."""
        return self.ema.module if self.ema is not None else self.model

    def _lr(self) -> float:
        if self.scheduler is not None:
            return self.scheduler.get_last_lr()[0]
        return float(self.optimizer.param_groups[0]["lr"])

    def step(self, batch: Any) -> dict[str, torch.Tensor]:
        """One optimisation step on ``batch`` (moved to :attr:`device` first); returns the detached metrics.

        Nothing in it reads a value back to the host: the metrics stay on the device until the loop
        logs them, every ``log_every`` steps.
        """
        return self._update(to_device(batch, self.device))

    def _update(self, batch: Any) -> dict[str, torch.Tensor]:
        with autocast(self.precision, device=self.device):
            out = self._forward(batch)
        # the loss terms are fp32 under autocast (reductions of fp32-promoted differences); float() makes it so
        total = sum(v.float() for k, v in out.items() if k.startswith("loss_"))
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        if self.grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.grad_clip)
        self.optimizer.step()
        if self.scheduler is not None:
            self.scheduler.step()
        if self.ema is not None:
            self.ema.update_parameters(self.model)
        return {**{k: v.detach() for k, v in out.items()}, "loss": total.detach()}

    def train(self) -> dict[str, float]:
        """Run (or resume) the loop to ``steps``; returns the last logged metrics (``train/*``, ``eval/*``)."""
        from tqdm.auto import tqdm

        from edar_rl import distributed as D
        from edar_rl.training_state import TRAINING_STATE_DIR, load_training_state, save_training_state

        ctx = self.distributed or D.DistributedContext()
        model, optimizer, scheduler, generators = self.model, self.optimizer, self.scheduler, self.generators
        state_model, state_optim = D.training_state_views(model, optimizer, ctx)
        state_dir = self.out_dir / TRAINING_STATE_DIR
        start = 0
        resume = state_dir.exists()
        D.barrier()  # every rank has looked before rank 0 can write a state
        if resume:
            start = load_training_state(state_dir, model=state_model, optimizer=state_optim, scheduler=scheduler,
                                        generators=generators, averaged=self.ema)["step"]
            D.load_rank_generators(state_dir, generators, ctx, seed=self.seed, step=start)
            logger.info("%s: resuming from step %d (%s)", self.desc, start, state_dir)
        loggers: list[Logger] = []
        if ctx.is_main:
            loggers = (list(self.loggers) if self.loggers is not None
                       else make_loggers(self.out_dir, tensorboard=self.tensorboard, resume=start > 0))
        t0 = time.perf_counter()

        def log(step: int, metrics: dict[str, float]) -> None:
            for lg in loggers:
                lg.log_metrics(metrics, step=step)

        def save(step: int) -> None:
            if not ctx.is_distributed:
                save_training_state(state_dir, model=model, optimizer=optimizer, scheduler=scheduler, step=step,
                                    generators=generators, averaged=self.ema)
                return
            # FSDP gathers the full state on every rank (a collective); only rank 0 writes it.
            snapshot = _Snapshot(state_model.state_dict()), _Snapshot(state_optim.state_dict())
            if ctx.is_main:
                save_training_state(state_dir, model=snapshot[0], optimizer=snapshot[1], scheduler=scheduler,
                                    step=step, generators=generators, averaged=self.ema)
            D.save_rank_generators(state_dir, generators, ctx)
            D.barrier()

        model.train()
        last: dict[str, float] = {}
        bar = tqdm(range(start, self.steps), initial=start, total=self.steps, desc=self.desc,
                   disable=not self.progress or not ctx.is_main)
        for step in bar:
            metrics = self.step(self.next_batch())
            done = step + 1
            if done % self.log_every == 0 or done == self.steps:
                metrics = ctx.all_reduce_mean(metrics)
                last = {f"train/{k}": float(v) for k, v in metrics.items()}
                last["train/lr"] = self._lr()
                last["time/seconds"] = time.perf_counter() - t0
                log(done, last)
                bar.set_postfix(loss=f"{last['train/loss']:.4f}")
            if (self.periodic_eval is not None and self.eval_every > 0 and done % self.eval_every == 0
                    and ctx.is_main):
                model.eval()
                self.trained_model.eval()
                scores = {f"eval/{k}": float(v) for k, v in self.periodic_eval(done).items()}
                model.train()
                log(done, scores)
                last.update(scores)
            if done % self.checkpoint_every == 0 and done < self.steps:
                save(done)
        save(self.steps)
        for lg in loggers:
            lg.close()
        model.eval()
        self.trained_model.eval()
        return last


class MetaWorldPeriodicEval:
    """``(agent, step) -> {"success_rate"}``: deterministic Meta-World rollouts of a training snapshot.

    The snapshot is saved to ``out_dir/step_<step>/agent`` and evaluated in-process on the
    fixed episodes ``0 .. episodes_per_task - 1`` of each task (goal ``i``, seed ``seed + i``);
    the per-episode results stay in ``out_dir/step_<step>/eval``.

    Args:
        out_dir: where snapshots and their results go.
        tasks: Meta-World task names.
        episodes_per_task: episodes per task.
        seed: evaluation seed of episode 0.
        max_episode_steps: env steps per episode.
        device: where the snapshot's policy runs (:func:`~edar_rl.devices.resolve_device`).
    """

    def __init__(self, out_dir: str | Path, *, tasks: Sequence[str], episodes_per_task: int = 2, seed: int = 1000,
                 max_episode_steps: int = 500, device: DeviceLike = "auto") -> None:
        self.out_dir, self.tasks = Path(out_dir), list(tasks)
        self.episodes_per_task, self.seed, self.max_episode_steps = int(episodes_per_task), int(seed), int(max_episode_steps)
        self.device = str(resolve_device(device))

    def __call__(self, agent: Agent, step: int) -> dict[str, float]:
        from edar_rl.agent import AgentEnvFactory, AgentPolicyFactory
        from edar_rl.eval.metaworld import evaluate_metaworld

        snapshot = self.out_dir / f"step_{step:07d}"
        agent.save_pretrained(snapshot / "agent")
        summary = evaluate_metaworld(
            AgentEnvFactory(str(snapshot / "agent"), max_episode_steps=self.max_episode_steps, device=self.device),
            policy_factory=AgentPolicyFactory(str(snapshot / "agent"), device=self.device),
            tasks=self.tasks, episodes_per_task=self.episodes_per_task, seed=self.seed,
            max_steps=self.max_episode_steps // agent.n_exec + 1, num_workers=0, out_dir=snapshot / "eval",
        )
        return {"success_rate": summary["task_mean"]}


def _write_summary(out_dir: Path, summary: dict[str, Any]) -> None:
    from edar_rl.checkpoint import atomic_write_json

    atomic_write_json(out_dir / "summary.json", summary)


def adamw_cosine(
    model: nn.Module, *, steps: int, lr: float, final_lr: float, betas: tuple[float, float], weight_decay: float,
    device: torch.device,
) -> tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.LRScheduler]:
    """Stage 2's optimiser: AdamW with a cosine decay ``lr -> final_lr`` over ``steps`` (fused on CUDA).

    What :func:`train_policy` and :func:`train_mlp` build (``optim/policy.yaml``'s fields), public so a
    benchmark or a custom loop updates a policy exactly as ``train-policy`` does.
    """
    optim = torch.optim.AdamW(model.parameters(), lr=float(lr), betas=tuple(betas), weight_decay=float(weight_decay),
                              fused=fused_optimizer(device))
    return optim, torch.optim.lr_scheduler.CosineAnnealingLR(optim, T_max=int(steps), eta_min=float(final_lr))


def train_edar(
    edar: EDAR,
    dataset: ChunkDataset,
    *,
    context: ContextSpec,
    out_dir: str | Path,
    steps: int = 3000,
    batch_size: int = 64,
    lr: float = 1e-3,
    final_lr: float = 1e-4,
    betas: tuple[float, float] = (0.9, 0.99),
    effect_weight: float = 0.2,
    latent_noise: float = 0.0,
    seed: int = 0,
    distributed: DistributedContext | None = None,
    log_every: int = 50,
    checkpoint_every: int = 500,
    tensorboard: bool = False,
    progress: bool = True,
    metadata: dict[str, Any] | None = None,
    precision: PrecisionOption = "fp32",
    compile: TrainingCompile = False,
    device: DeviceLike = "auto",
) -> dict[str, Any]:
    """Stage 1: train ``edar`` on ``dataset`` with :class:`~edar_rl.objectives.EDARLoss`, save it to ``out_dir/edar``.

    Adam with a cosine decay ``lr -> final_lr`` (:func:`~edar_rl.objectives.make_edar_optimizer`),
    batches from :func:`~edar_rl.data.training_batches.sample_batch` drawn with a generator seeded ``seed``
    (``seed + rank`` under torchrun). The checkpoint's metadata holds the dataset's
    normalisation statistics and ``context``, so an :class:`~edar_rl.agent.Agent` can be
    built from it alone. Resumable (see :class:`Trainer`).

    Args:
        edar: the model (built after :func:`seed_everything` for a reproducible initialisation).
        dataset: a normalising :class:`~edar_rl.data.ChunkDataset` matching ``context``
            (:func:`~edar_rl.data.training_batches.make_chunk_dataset`).
        context: where ``X_t`` comes from.
        out_dir: the run folder (``edar/``, ``summary.json``, ``metrics/``, ``training_state/``).
        steps / batch_size / lr / final_lr / betas: the optimisation recipe.
        effect_weight: ``λ`` of ``L_act + λ L_eff``.
        latent_noise: relative noise on the latent the decoder reads (a departure from the paper, off
            by default; see :class:`~edar_rl.objectives.EDARLoss`).
        seed: seed of the batch generator.
        distributed: the torchrun job's context (default: one process).
        log_every / checkpoint_every / tensorboard / progress: see :class:`Trainer`.
        metadata: extra checkpoint metadata (e.g. the recipe's config as ``train_config``).
        precision / compile: bf16 autocast and ``torch.compile`` of the step, see :class:`Trainer`
            (``"auto"``: both on CUDA, neither on the CPU).
        device: where EDAR trains (``"auto"``: the GPU when there is one; see :mod:`edar_rl.devices`);
            ``edar`` is moved there and stays there. Under torchrun the ``distributed`` context's device.

    Returns:
        ``{"edar_dir", "steps", "train/...", "time/seconds"}`` (also ``out_dir/summary.json``).
    """
    from edar_rl import distributed as D
    from edar_rl.data.training_batches import sample_batch
    from edar_rl.modules import EDAR
    from edar_rl.objectives import EDARLoss, make_edar_optimizer

    dctx = distributed or D.DistributedContext()
    device = _training_device(dctx, device)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    edar.to(device)
    loss_fn = EDARLoss(edar, effect_weight=float(effect_weight), latent_noise=float(latent_noise))
    # Wrapped before the optimiser is built (FSDP replaces the parameters); same init on every rank.
    train_loss = D.wrap_model(loss_fn, dctx.strategy, context=dctx)
    if dctx.rank > 0:
        torch.manual_seed(D.rank_seed(int(seed), dctx.rank))
    # the fused kernel exists for CPU and CUDA parameters only (the device tests run on "meta")
    optim, sched = make_edar_optimizer(edar, total_steps=int(steps), lr=float(lr), final_lr=float(final_lr),
                                       betas=tuple(betas), fused=device.type in ("cpu", "cuda"))
    gen = torch.Generator().manual_seed(D.rank_seed(int(seed), dctx.rank))

    def next_batch():  # drawn on the CPU; the Trainer copies it to the device
        return sample_batch(dataset, context, int(batch_size), gen)

    last = Trainer(
        model=edar, loss_fn=train_loss, optimizer=optim, scheduler=sched, next_batch=next_batch, steps=int(steps),
        out_dir=out_dir, generators={"data": gen}, log_every=log_every, checkpoint_every=checkpoint_every,
        tensorboard=tensorboard, progress=progress, desc="train-edar", distributed=dctx, seed=int(seed),
        precision=precision, compile=compile, device=device,
    ).train()
    final = D.export_module(edar, dctx, lambda: EDAR(edar.config))
    summary = {"edar_dir": str(out_dir / "edar"), "steps": int(steps), **last}
    if not dctx.is_main:
        D.barrier()  # rank 0 writes the checkpoint
        return summary
    final.save_pretrained(
        out_dir / "edar",
        metadata={
            "normalization": dataset.normalizer.to_dict(),
            "context": context.to_dict(),
            "dataset": str(Path(dataset.dataset.path).resolve()),
            **(metadata or {}),
            "steps": int(steps),
        },
    )
    _write_summary(out_dir, summary)
    D.barrier()
    return summary


def _training_device(dctx: DistributedContext, device: DeviceLike) -> torch.device:
    # a torchrun job's rank has its device from init_distributed; one process resolves the option
    return dctx.device if dctx.is_distributed else prepare_device(resolve_device(device))


def _latent_targets(dataset, context, edar, steps: int, batch_size: int, max_bytes: int = 1 << 30):
    # EDAR is frozen in stage 2: encode every chunk once (training_batches.encode_latent_table) when the run
    # draws at least as many chunks as the dataset has and the table fits in max_bytes; otherwise
    # encoding each batch is cheaper.
    from edar_rl.data.training_batches import encode_latent_table

    if edar is None:
        return None
    size = dataset.meta.num_frames * edar.config.num_latent_tokens * edar.config.latent_dim * 4
    if int(steps) * int(batch_size) < len(dataset) or size > max_bytes:
        return None
    t0 = time.perf_counter()
    table = encode_latent_table(dataset, context, edar)
    logger.info("Encoded the latent targets of %d chunks once (%.1f s, %.1f MiB).", len(dataset),
                time.perf_counter() - t0, size / 2**20)
    return table


def train_policy(
    dataset: ChunkDataset,
    *,
    context: ContextSpec,
    out_dir: str | Path,
    edar: EDAR | None = None,
    interface: str = "latent",
    preset: str = "cpu_small",
    backbone: dict[str, Any] | None = None,
    num_inference_steps: int = 10,
    instruction: dict[str, Any] | None = None,
    n_exec: int = 8,
    steps: int = 4000,
    batch_size: int = 64,
    lr: float = 1e-3,
    final_lr: float = 1e-5,
    betas: tuple[float, float] = (0.9, 0.99),
    weight_decay: float = 0.0,
    stats_samples: int = 4096,
    target_statistics: TargetStatistics = "per_dimension",
    seed: int = 0,
    distributed: DistributedContext | None = None,
    periodic_eval: Callable[[Agent, int], Mapping[str, float]] | None = None,
    eval_every: int = 0,
    log_every: int = 50,
    checkpoint_every: int = 500,
    tensorboard: bool = False,
    progress: bool = True,
    precision: PrecisionOption = "fp32",
    compile: TrainingCompile = False,
    time_sampling: str = "uniform",
    device: DeviceLike = "auto",
    ema_decay: float | None = None,
    state_noise: float = 0.0,
) -> dict[str, Any]:
    """Stage 2: train the flow-matching policy (EDAR frozen) or a baseline interface; save the agent.

    The policy predicts EDAR latents ``Z_t = f_θ(A_t, X_t)`` (``interface="latent"``, or
    ``"action_only_latent"`` for an action-only EDAR) or the raw normalised chunk
    (``"raw_chunk"``, no EDAR). Its targets are normalised with statistics fitted on
    ``stats_samples`` training chunks (stored in the policy). AdamW with a cosine decay
    ``lr -> final_lr``, gradient norm clipped at 1. The result is a self-contained
    :class:`~edar_rl.agent.Agent` folder ``out_dir/agent``. Resumable (see :class:`Trainer`).

    Args:
        dataset: the demonstrations (:func:`~edar_rl.data.training_batches.make_chunk_dataset`).
        context: where ``X_t`` comes from (for a latent interface: the one EDAR was trained with).
        out_dir: the run folder.
        edar: the frozen stage-1 model (required unless ``interface="raw_chunk"``).
        interface: ``"latent"``, ``"action_only_latent"`` or ``"raw_chunk"``.
        preset: :class:`~edar_rl.policies.FlowBackboneConfig` preset.
        backbone: size overrides of the preset (e.g. ``{"hidden_dim": 64, "depth": 3}``).
        num_inference_steps: Euler steps of sampling.
        instruction: the instruction encoder (:func:`~edar_rl.policies.instruction.make_instruction_encoder`
            arguments, default ``{"kind": "hashed", "dim": 64}``).
        n_exec: actions executed per chunk by the agent.
        steps / batch_size / lr / final_lr / betas / weight_decay: the optimisation recipe.
        stats_samples: chunks the target statistics are fitted on.
        target_statistics: ``"per_dimension"`` (default: one mean/std per target dimension, pooled
            over the ``T`` tokens) or ``"per_coordinate"`` (one per ``(token, dimension)``: EDAR's
            ``K`` register tokens are not exchangeable, so pooling leaves them off unit scale and
            off centre). See :meth:`~edar_rl.policies.LatentFlowPolicy.fit_target_statistics`.
        seed: seed of the batch generator (``seed + 1``).
        distributed: the torchrun job's context (default: one process).
        periodic_eval: ``(agent snapshot, step) -> {name: value}`` every ``eval_every`` steps
            (e.g. :class:`MetaWorldPeriodicEval`), logged under ``eval/``.
        log_every / checkpoint_every / tensorboard / progress: see :class:`Trainer`.
        precision / compile: bf16 autocast and ``torch.compile`` of the step, see :class:`Trainer`.
        time_sampling: the flow-matching time law, ``"uniform"`` (the paper's) or ``"beta"`` (pi0's), see
            :class:`~edar_rl.objectives.FlowMatchingLoss`.
        device: where the policy trains (``"auto"``: the GPU when there is one; see :mod:`edar_rl.devices`).
            The frozen ``edar`` moves there too, with the instruction table and the latent-target table;
            the target statistics are fitted from a sample encoded there. Under torchrun the
            ``distributed`` context's device.
        ema_decay: save (and periodically evaluate) an exponential moving average of the policy's weights
            instead of the last iterate (:mod:`edar_rl.ema`; e.g. ``0.9999``, Diffusion Policy's) as
            ``out_dir/agent``, and the last iterate as ``out_dir/agent_last_iterate`` (:data:`LAST_ITERATE_AGENT`).
            ``None`` (default, the paper's recipe as far as it says): the last iterate, as ``out_dir/agent``.
        state_noise: std of Gaussian noise added to the normalised proprio state of every training batch
            (:func:`~edar_rl.data.training_batches.add_state_noise`; drawn from its own generator, saved with
            the training state). 0 (default): none, the paper's recipe.

    Returns:
        ``{"agent_dir", "interface", "steps", "train/...", "time/seconds"}`` (also
        ``out_dir/summary.json``); :meth:`Agent.from_pretrained(summary["agent_dir"])
        <edar_rl.agent.Agent.from_pretrained>` loads the agent.

    Raises:
        ValueError: a latent interface without ``edar``, or an EDAR trained on other chunks.
    """
    if target_statistics not in _TARGET_STATISTICS:
        raise ValueError(f"target_statistics must be one of {_TARGET_STATISTICS}, got {target_statistics!r}.")
    from edar_rl import distributed as D
    from edar_rl.agent import Agent
    from edar_rl.data.training_batches import TargetBuilder, context_shape, sample_batch
    from edar_rl.objectives.flow_matching import FlowMatchingLoss
    from edar_rl.policies import FlowBackboneConfig, LatentFlowPolicy
    from edar_rl.policies.instruction import make_instruction_encoder

    dctx = distributed or D.DistributedContext()
    device = _training_device(dctx, device)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    action_dim = dataset.normalizer.features["action"].dim
    if interface != "raw_chunk" and edar is None:
        raise ValueError(f"interface={interface!r} trains in EDAR's latent space: pass edar= (the stage-1 model), "
                         f"or use interface='raw_chunk'.")
    if edar is not None and (edar.config.chunk_size != dataset.chunk_size or edar.config.action_dim != action_dim):
        raise ValueError(
            f"EDAR was trained on chunks of {edar.config.chunk_size}x{edar.config.action_dim}, but the dataset "
            f"gives {dataset.chunk_size}x{action_dim}; use the same chunk size or retrain EDAR."
        )
    if edar is not None:
        edar = edar.eval().requires_grad_(False).to(device)
    instruction = dict(instruction or _DEFAULT_INSTRUCTION)
    table = make_instruction_encoder(**instruction).encode(list(dataset.instructions)).float()  # (tasks, E)
    targets = TargetBuilder(interface, edar, table.to(device))

    n_ctx, d_ctx = context_shape(dataset, context)
    tokens, token_dim = ((dataset.chunk_size, action_dim) if interface == "raw_chunk"
                         else (edar.config.num_latent_tokens, edar.config.latent_dim))
    config = FlowBackboneConfig.from_preset(
        preset, num_tokens=tokens, token_dim=token_dim, context_dim=d_ctx, num_context_tokens=n_ctx,
        state_dim=context.policy_state_dim(dataset.normalizer.features["state"].dim), instruction_dim=table.shape[-1],
        **dict(backbone or {}),
    )

    def build() -> LatentFlowPolicy:
        return LatentFlowPolicy(config, interface=interface, num_inference_steps=int(num_inference_steps))

    policy = build().to(device)
    gen = torch.Generator().manual_seed(int(seed) + 1)
    fit = targets(to_device(sample_batch(dataset, context, int(stats_samples), gen), device))
    policy.fit_target_statistics(fit.get(targets.key), per_token=target_statistics == "per_coordinate")

    loss_fn = FlowMatchingLoss(policy, time_sampling=time_sampling)
    loss_fn.set_keys(target=targets.key, state=K.STATE_NORM_KEY)
    # Wrapped before the optimiser is built (FSDP replaces the parameters). Every rank fitted the
    # same target statistics from the same sample; from here on each samples its own batches.
    train_loss = D.wrap_model(loss_fn, dctx.strategy, context=dctx)
    if dctx.rank > 0:
        torch.manual_seed(D.rank_seed(int(seed), dctx.rank))
        gen.manual_seed(D.rank_seed(int(seed) + 1, dctx.rank))
    # built where EDAR is (the training device), for the training batches
    targets.latent_table = _latent_targets(dataset, context, edar, steps, batch_size)
    optim, sched = adamw_cosine(policy, steps=steps, lr=lr, final_lr=final_lr, betas=betas, weight_decay=weight_decay,
                                 device=device)

    def make_agent(p: nn.Module) -> Agent:
        return Agent(p, edar, context=context, normalization=dataset.normalizer, instruction=instruction,
                     n_exec=int(n_exec), chunk_size=dataset.chunk_size, action_dim=action_dim)

    next_batch, generators = _stage2_batches(dataset, context, batch_size, targets, device, gen, state_noise,
                                             noise_seed=D.rank_seed(int(seed) + 2, dctx.rank))

    def evaluate(step: int) -> Mapping[str, float]:
        return periodic_eval(make_agent(trainer.trained_model), step)

    trainer = Trainer(
        model=policy, loss_fn=train_loss, optimizer=optim, scheduler=sched, next_batch=next_batch, steps=int(steps),
        out_dir=out_dir, generators=generators, grad_clip=1.0, log_every=log_every, checkpoint_every=checkpoint_every,
        tensorboard=tensorboard, progress=progress,
        desc=f"train-policy[{interface}]", distributed=dctx, seed=int(seed),
        periodic_eval=evaluate if periodic_eval is not None and eval_every > 0 else None, eval_every=eval_every,
        precision=precision, compile=compile, device=device, ema_decay=ema_decay,
    )
    last = trainer.train()
    last_iterate = policy
    # the average is a plain module (never FSDP-sharded: the Trainer refuses that pairing)
    policy = trainer.ema.module if trainer.ema is not None else D.export_module(policy, dctx, build)
    summary = {"agent_dir": str(out_dir / "agent"), "interface": interface, "steps": int(steps),
               "ema_decay": ema_decay, "state_noise": float(state_noise), **last}
    if not dctx.is_main:
        D.barrier()  # rank 0 writes the agent
        return summary
    make_agent(policy).save_pretrained(out_dir / "agent")
    if trainer.ema is not None:  # the same run's last iterate beside it, so what the average buys can be measured
        make_agent(last_iterate).save_pretrained(out_dir / LAST_ITERATE_AGENT)
    _write_summary(out_dir, summary)
    D.barrier()
    return summary


def _stage2_batches(dataset: ChunkDataset, context: ContextSpec, batch_size: int, targets: TargetBuilder,
                    device: torch.device, gen: torch.Generator, state_noise: float, *, noise_seed: int
                    ) -> tuple[Callable[[], TensorDictBase], dict[str, torch.Generator]]:
    """Stage 2's batch stream (the policy's and the MLP peer's): ``(next_batch, generators for the Trainer)``.

    A batch is drawn from ``gen``, its proprio state perturbed by ``state_noise`` (its own generator, seeded
    ``noise_seed``), then moved to ``device`` where ``targets`` looks up (or encodes) its targets.
    """
    from edar_rl.data.training_batches import add_state_noise, sample_batch

    noise_gen = torch.Generator().manual_seed(int(noise_seed))

    def next_batch() -> TensorDictBase:
        batch = add_state_noise(sample_batch(dataset, context, int(batch_size), gen), state_noise, noise_gen)
        return targets(to_device(batch, device))

    # the noise generator is saved only when it draws, so states written without the option resume as before
    return next_batch, {"data": gen, **({"state_noise": noise_gen} if state_noise > 0 else {})}


def train_mlp(
    dataset: ChunkDataset,
    *,
    context: ContextSpec,
    out_dir: str | Path,
    hidden_dim: int = 256,
    depth: int = 3,
    instruction: dict[str, Any] | None = None,
    n_exec: int = 8,
    steps: int = 4000,
    batch_size: int = 64,
    lr: float = 1e-3,
    final_lr: float = 1e-5,
    betas: tuple[float, float] = (0.9, 0.99),
    weight_decay: float = 0.0,
    seed: int = 0,
    log_every: int = 50,
    checkpoint_every: int = 500,
    tensorboard: bool = False,
    progress: bool = True,
    device: DeviceLike = "auto",
    ema_decay: float | None = None,
    state_noise: float = 0.0,
) -> dict[str, Any]:
    """The MLP peer: chunked behaviour cloning with TorchRL's ``BCLoss`` (MSE over valid chunk steps).

    Same data, optimiser, schedule, clipping and batch stream (generator ``seed + 1``) as
    :func:`train_policy`; the policy is an :class:`~edar_rl.policies.MLPChunkPolicy` regressing
    the normalised chunk, executed through ``RawChunkTransform``. The agent folder
    ``out_dir/agent`` loads with :class:`~edar_rl.agent.MLPAgent`.

    Args:
        dataset / context / out_dir / instruction / n_exec: as in :func:`train_policy`.
        hidden_dim / depth: the MLP's hidden width and number of hidden layers.
        steps / batch_size / lr / final_lr / betas / weight_decay / seed: as in :func:`train_policy`.
        log_every / checkpoint_every / tensorboard / progress: see :class:`Trainer`.
        device: where the MLP trains (``"auto"``: the GPU when there is one), with its instruction table.
        ema_decay: save an exponential moving average of the weights, as in :func:`train_policy`.
        state_noise: noise on the normalised proprio state of the batches, as in :func:`train_policy`.

    Returns:
        ``{"agent_dir", "interface": "mlp", "steps", "train/loss_bc", ...}`` (also ``out_dir/summary.json``).
    """
    from torchrl.objectives import BCLoss

    from edar_rl.agent import MLPAgent
    from edar_rl.data.training_batches import TargetBuilder, context_shape
    from edar_rl.policies.instruction import make_instruction_encoder
    from edar_rl.policies.mlp import MLPChunkActor, MLPChunkPolicy

    device = prepare_device(resolve_device(device))
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    action_dim = dataset.normalizer.features["action"].dim
    instruction = dict(instruction or _DEFAULT_INSTRUCTION)
    table = make_instruction_encoder(**instruction).encode(list(dataset.instructions)).float()
    targets = TargetBuilder("raw_chunk", None, table.to(device))  # adds the instruction embedding only
    policy = MLPChunkPolicy(context.policy_state_dim(dataset.normalizer.features["state"].dim), context_shape(dataset, context),
                            table.shape[-1], dataset.chunk_size, action_dim, hidden_dim=hidden_dim,
                            depth=depth).to(device)
    loss_fn = BCLoss(MLPChunkActor(policy, state_key=K.STATE_NORM_KEY), loss_function="mse")
    # mean over the valid (step, action) elements: the padded steps past an episode's end are not targets
    loss_fn.set_keys(action=K.ACTION_CHUNK_KEY, pad_mask=K.ACTION_IS_PAD_KEY)
    optim, sched = adamw_cosine(policy, steps=steps, lr=lr, final_lr=final_lr, betas=betas, weight_decay=weight_decay,
                                 device=device)
    gen = torch.Generator().manual_seed(int(seed) + 1)
    next_batch, generators = _stage2_batches(dataset, context, batch_size, targets, device, gen, state_noise,
                                             noise_seed=int(seed) + 2)
    trainer = Trainer(
        model=policy, loss_fn=loss_fn, optimizer=optim, scheduler=sched, next_batch=next_batch,
        steps=int(steps), out_dir=out_dir, generators=generators, grad_clip=1.0, log_every=log_every,
        checkpoint_every=checkpoint_every, tensorboard=tensorboard, progress=progress, desc="train-mlp",
        seed=int(seed), device=device, ema_decay=ema_decay,
    )
    last = trainer.train()

    def save_agent(module: nn.Module, folder: str) -> None:
        MLPAgent(module, None, context=context, normalization=dataset.normalizer, instruction=instruction,
                 n_exec=int(n_exec), chunk_size=dataset.chunk_size, action_dim=action_dim).save_pretrained(out_dir / folder)

    save_agent(trainer.trained_model, "agent")
    if trainer.ema is not None:  # the last iterate beside the average, as train_policy does
        save_agent(policy, LAST_ITERATE_AGENT)
    summary = {"agent_dir": str(out_dir / "agent"), "interface": "mlp", "steps": int(steps), "ema_decay": ema_decay,
               "state_noise": float(state_noise), **last}
    _write_summary(out_dir, summary)
    return summary
