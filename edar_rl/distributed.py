"""Training on several processes: DDP and FSDP under ``torchrun``, and the rank-0-only chores.

Both training stages run unchanged on one process; under ``torchrun`` with
``distributed=ddp`` or ``distributed=fsdp`` they become data parallel::

    torchrun --standalone --nproc_per_node=4 -m edar_rl.cli train-edar distributed=ddp data.dir=... out_dir=...
    torchrun --standalone --nproc_per_node=8 -m edar_rl.cli train-edar +paper=metaworld distributed=fsdp ...
    torchrun --nnodes=2 --nproc_per_node=8 --rdzv_backend=c10d --rdzv_endpoint=HOST:29500 \\
        -m edar_rl.cli train-policy distributed=fsdp ...

What changes with ``world_size > 1``:

* :func:`init_distributed` reads torchrun's ``RANK`` / ``WORLD_SIZE`` / ``LOCAL_RANK``
  and starts a process group (NCCL on CUDA, one GPU per local rank; gloo on CPU, or with
  ``device=cpu``). Without torchrun it starts nothing and returns a single-process context on
  the run's ``device`` (``auto``: the GPU when there is one).
* :func:`wrap_model` wraps the **loss module** (whose ``forward`` runs the model):
  ``"ddp"`` in :class:`~torch.nn.parallel.DistributedDataParallel` (gradients
  all-reduced during backward), ``"fsdp"`` with FSDP2's
  :func:`torch.distributed.fsdp.fully_shard` (each transformer block a unit, then the
  root; parameters, gradients and optimiser state sharded across ranks). The
  optimiser must be built *after* wrapping (FSDP replaces the parameters).
* Each rank samples different batches (the data generator is seeded ``seed + rank``)
  and draws different noise (torch's global generator is re-seeded ``seed + rank``
  after the model is built, so that every rank starts from the same weights). The
  effective batch is ``world_size * batch_size``.
* Only rank 0 writes checkpoints, metrics and progress bars. The resumable training
  state holds the *unwrapped* module's full state dict (for FSDP gathered from the
  shards with :func:`torch.distributed.checkpoint.state_dict.get_model_state_dict`),
  so a state written by a 4-GPU FSDP run resumes on one CPU and vice versa; every
  rank's generators are saved (ranks > 0 in ``rank<r>_rng.safetensors`` beside the
  state), so a resumed run continues exactly as an uninterrupted one at the same
  world size.

FSDP2 runs on CPU with gloo in torch 2.13 (the tests use it); the paper preset is
where it pays off.
"""

from __future__ import annotations

import datetime
import logging
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import torch
import torch.distributed as dist
from safetensors.torch import load_file, save_file
from torch import nn

from edar_rl.devices import DeviceLike
from edar_rl.errors import UserValueError

__all__ = [
    "Strategy",
    "STRATEGIES",
    "DistributedContext",
    "launched_by_torchrun",
    "init_distributed",
    "wrap_model",
    "is_main_process",
    "barrier",
    "rank_seed",
    "FullStateModule",
    "FullStateOptimizer",
    "training_state_views",
    "save_rank_generators",
    "load_rank_generators",
    "export_module",
    "destroy_distributed",
]

logger = logging.getLogger(__name__)

Strategy = Literal["none", "ddp", "fsdp"]
STRATEGIES: tuple[str, ...] = ("none", "ddp", "fsdp")
_TORCHRUN_VARS = ("RANK", "WORLD_SIZE", "LOCAL_RANK")


@dataclass(frozen=True)
class DistributedContext:
    """Who this process is in the job.

    Args:
        strategy: ``"none"``, ``"ddp"`` or ``"fsdp"``.
        rank: global rank (0 on one process).
        world_size: number of processes.
        local_rank: rank on this node (the GPU index on CUDA).
        device: where this rank's model and batches live.
        backend: the process group's backend, ``None`` without one.
    """

    strategy: Strategy = "none"
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    backend: str | None = None

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def is_distributed(self) -> bool:
        return self.backend is not None

    def all_reduce_mean(self, metrics: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Average scalar metrics over ranks (for logging); identity on one process."""
        if not self.is_distributed or not metrics:
            return metrics
        names = sorted(metrics)
        flat = torch.stack([metrics[k].detach().float().reshape(()) for k in names]).to(self.device)
        dist.all_reduce(flat, op=dist.ReduceOp.SUM)
        flat = (flat / self.world_size).cpu()
        return {k: flat[i] for i, k in enumerate(names)}


def launched_by_torchrun() -> bool:
    """``True`` when torchrun (or any launcher setting ``RANK``/``WORLD_SIZE``/``LOCAL_RANK``) started us."""
    return all(v in os.environ for v in _TORCHRUN_VARS)


def init_distributed(
    strategy: Strategy = "ddp", *, device: DeviceLike = "auto", backend: str | None = None, timeout_s: float = 1800.0
) -> DistributedContext:
    """Start the process group torchrun prepared; a single-process context otherwise.

    Args:
        strategy: the training strategy the caller will pass to :func:`wrap_model`.
        device: where this process computes (:func:`edar_rl.devices.resolve_device`): on one process
            ``"auto"`` is the current GPU when CUDA is available, else the CPU; under torchrun
            ``"auto"`` / ``"cuda"`` give each rank the GPU ``LOCAL_RANK`` (``cuda:N`` is only accepted
            with one process per node) and ``"cpu"`` keeps every rank on the CPU with gloo.
        backend: process-group backend; default ``"nccl"`` on CUDA, else ``"gloo"`` (``"gloo"``
            puts the ranks on the CPU).
        timeout_s: collective timeout.

    Returns:
        The :class:`DistributedContext` (``strategy="none"`` and no process group without torchrun;
        its ``device`` is where the caller puts the model and the batches).

    Raises:
        ValueError: unknown strategy, or torchrun started several processes with ``strategy="none"``
            (each would train the full model alone and overwrite the others' files).
        UserValueError: a device this machine does not have (``cuda`` without CUDA, ``cuda:N`` with
            several ranks per node).
    """
    from edar_rl.devices import prepare_device, resolve_device

    if strategy not in STRATEGIES:
        raise ValueError(f"distributed must be one of {list(STRATEGIES)}, got {strategy!r}.")
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if strategy == "none":
        if launched_by_torchrun() and world > 1:
            raise ValueError(
                f"Launched by torchrun with WORLD_SIZE={world} but distributed=none: every process would train "
                "alone and write the same files. Pass distributed=ddp (or fsdp), or run without torchrun."
            )
        return DistributedContext(device=prepare_device(resolve_device(device)))
    if not launched_by_torchrun():
        logger.warning(
            "distributed=%s but not launched by torchrun (no RANK/WORLD_SIZE/LOCAL_RANK): training on one "
            "process. Launch with: torchrun --standalone --nproc_per_node=N -m edar_rl.cli ...", strategy
        )
        return DistributedContext(device=prepare_device(resolve_device(device)))
    rank, local_rank = int(os.environ["RANK"]), int(os.environ["LOCAL_RANK"])
    requested = resolve_device(device)
    use_cuda = requested.type == "cuda" and backend in (None, "nccl")
    if backend is None:
        backend = "nccl" if use_cuda else "gloo"
    if use_cuda:
        named = _named_cuda_index(device)
        if named is not None and int(os.environ.get("LOCAL_WORLD_SIZE", "1")) > 1:
            raise UserValueError(f"device={device} under torchrun with several ranks per node",
                                 hint="write device=cuda (or auto): each rank takes the GPU of its LOCAL_RANK")
        device = prepare_device(torch.device("cuda", named if named is not None else local_rank))
    else:
        device = torch.device("cpu")
    if not dist.is_initialized():
        dist.init_process_group(backend=backend, timeout=datetime.timedelta(seconds=timeout_s))
    logger.info("rank %d/%d (local %d) on %s, backend %s, strategy %s", rank, world, local_rank, device,
                backend, strategy)
    return DistributedContext(strategy=strategy, rank=rank, world_size=world, local_rank=local_rank, device=device,
                              backend=backend)


def _named_cuda_index(device: DeviceLike) -> int | None:
    # the N of an explicit "cuda:N" (or torch.device("cuda", N)); None for auto / cuda
    if isinstance(device, torch.device):
        return device.index
    _, _, index = str(device or "").partition(":")
    return int(index) if index else None


def destroy_distributed() -> None:
    """Tear the process group down (safe to call without one)."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def is_main_process() -> bool:
    """Rank 0, or no process group."""
    return not (dist.is_available() and dist.is_initialized()) or dist.get_rank() == 0


def barrier() -> None:
    """Wait for every rank (no-op without a process group)."""
    if dist.is_available() and dist.is_initialized():
        dist.barrier()


def rank_seed(seed: int, rank: int) -> int:
    """The seed rank ``rank`` uses for its data and noise (rank 0 keeps ``seed``: one process is unchanged)."""
    return int(seed) + int(rank)


def _default_shard_types() -> tuple[type[nn.Module], ...]:
    from edar_rl.modules.blocks import DualBranchBlock, TransformerBlock

    return (TransformerBlock, DualBranchBlock, nn.TransformerEncoderLayer, nn.TransformerDecoderLayer)


def wrap_model(
    module: nn.Module,
    strategy: Strategy,
    *,
    context: DistributedContext | None = None,
    shard_types: Iterable[type[nn.Module]] | None = None,
) -> nn.Module:
    """Make ``module`` (a loss module whose ``forward`` runs the trained model) data parallel.

    Args:
        module: the module whose ``forward`` computes the loss; it is moved to the context's device.
        strategy: ``"none"`` (returned as is), ``"ddp"`` or ``"fsdp"``.
        context: from :func:`init_distributed` (its device); default CPU.
        shard_types: FSDP units (each instance sharded on its own, then the root); default the
            transformer blocks of EDAR and the flow backbone.

    Returns:
        ``module`` itself for ``"none"``; a ``DistributedDataParallel`` for ``"ddp"`` (the parameters
        stay those of ``module``); for ``"fsdp"`` a root module whose ``forward`` is ``module``'s,
        with ``module`` sharded in place (its parameters become DTensors: build the optimiser
        afterwards, from the unwrapped model's ``parameters()``).

    Raises:
        RuntimeError: ``"ddp"`` / ``"fsdp"`` without a process group (not launched by torchrun).
    """
    if strategy not in STRATEGIES:
        raise ValueError(f"distributed must be one of {list(STRATEGIES)}, got {strategy!r}.")
    if strategy == "none":
        return module
    if not (dist.is_available() and dist.is_initialized()):
        raise RuntimeError(
            f"wrap_model(strategy={strategy!r}) needs a process group: launch with "
            "`torchrun --standalone --nproc_per_node=N -m edar_rl.cli <command> distributed=" + strategy + " ...` "
            "(init_distributed() starts the group), or use distributed=none."
        )
    device = context.device if context is not None else torch.device("cpu")
    module.to(device)
    if strategy == "ddp":
        from torch.nn.parallel import DistributedDataParallel

        return DistributedDataParallel(module, device_ids=[device.index] if device.type == "cuda" else None)
    from torch.distributed.fsdp import fully_shard

    types = tuple(shard_types) if shard_types is not None else _default_shard_types()
    # Inner units first, the root last (it keeps the parameters no unit owns: embeddings, heads).
    units = [m for m in module.modules() if m is not module and isinstance(m, types)]
    for unit in units:
        fully_shard(unit)
    root = _ShardRoot(module)
    fully_shard(root)
    return root


class _ShardRoot(nn.Module):
    """FSDP's root: owns the loss's trainable children, and its ``forward`` is the loss's.

    FSDP calls ``named_parameters(remove_duplicate=False)`` on every module of the tree it
    shards, which TorchRL's ``LossModule.named_parameters`` does not accept; so the loss module
    itself stays outside the tree (a plain attribute) and only its children (the model) are
    registered here.
    """

    def __init__(self, loss: nn.Module) -> None:
        super().__init__()
        self.models = nn.ModuleList(m for m in loss.children() if any(p.requires_grad for p in m.parameters()))
        owned = {id(p) for p in self.models.parameters()}
        stray = [n for n, p in nn.Module.named_parameters(loss) if p.requires_grad and id(p) not in owned]
        if stray:
            raise ValueError(
                f"FSDP: {type(loss).__name__} has trainable parameters outside its child modules ({stray}); "
                "put them in a submodule, or use distributed=ddp."
            )
        self.__dict__["loss"] = loss

    def forward(self, *args: Any, **kwargs: Any) -> Any:
        return self.loss(*args, **kwargs)


# -- full (unsharded) state for checkpoints --------------------------------------------------
def _options(**kw):
    from torch.distributed.checkpoint.state_dict import StateDictOptions

    return StateDictOptions(full_state_dict=True, **kw)


class FullStateModule:
    """A module's *full* state dict through :func:`~edar_rl.training_state.save_training_state`'s interface.

    For an FSDP-sharded module, ``state_dict()`` all-gathers the shards (a collective: every rank
    calls it) and ``load_state_dict(full)`` shards a full state dict back; the keys are those of the
    unwrapped module, so the training state is the same as a single-process run's.
    """

    def __init__(self, module: nn.Module) -> None:
        self.module = module

    def state_dict(self) -> dict[str, torch.Tensor]:
        from torch.distributed.checkpoint.state_dict import get_model_state_dict

        return get_model_state_dict(self.module, options=_options())

    def load_state_dict(self, state_dict: dict[str, torch.Tensor]) -> Any:
        from torch.distributed.checkpoint.state_dict import set_model_state_dict

        return set_model_state_dict(self.module, state_dict, options=_options())


class FullStateOptimizer:
    """The optimiser counterpart of :class:`FullStateModule`, in torch's integer-indexed layout.

    DCP's full optimiser state is keyed by parameter name; this maps the names to the integer
    ids of :meth:`torch.optim.Optimizer.state_dict` (in ``param_groups`` order) and back, so the
    saved state is interchangeable with an unsharded run's.
    """

    def __init__(self, module: nn.Module, optimizer: torch.optim.Optimizer) -> None:
        self.module, self.optimizer = module, optimizer

    def state_dict(self) -> dict[str, Any]:
        from torch.distributed.checkpoint.state_dict import get_optimizer_state_dict

        osd = get_optimizer_state_dict(self.module, self.optimizer, options=_options())
        ids: dict[str, int] = {}
        groups = []
        for group in osd["param_groups"]:
            params = []
            for name in group["params"]:
                ids[name] = len(ids)
                params.append(ids[name])
            groups.append({**group, "params": params})
        return {"state": {ids[n]: s for n, s in osd["state"].items()}, "param_groups": groups}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        from torch.distributed.checkpoint.state_dict import get_optimizer_state_dict, set_optimizer_state_dict

        # The names, in the optimiser's param_groups order (what state_dict() numbered).
        current = get_optimizer_state_dict(self.module, self.optimizer, options=_options())
        names = [n for g in current["param_groups"] for n in g["params"]]
        groups = []
        for group in state_dict["param_groups"]:
            groups.append({**group, "params": [names[int(i)] for i in group["params"]]})
        osd = {"state": {names[int(i)]: s for i, s in state_dict["state"].items()}, "param_groups": groups}
        set_optimizer_state_dict(self.module, self.optimizer, osd, options=_options())


def training_state_views(
    model: nn.Module, optimizer: torch.optim.Optimizer, context: DistributedContext | None
) -> tuple[Any, Any]:
    """What to hand to ``save/load_training_state``: full-state views for FSDP, the objects themselves otherwise."""
    if context is not None and context.strategy == "fsdp" and context.is_distributed:
        return FullStateModule(model), FullStateOptimizer(model, optimizer)
    return model, optimizer


def _rank_rng_path(state_dir: Path, rank: int) -> Path:
    return Path(state_dir) / f"rank{rank}_rng.safetensors"


def save_rank_generators(
    state_dir: str | os.PathLike, generators: dict[str, torch.Generator], context: DistributedContext
) -> None:
    """Ranks > 0 write their torch and named generator states beside rank 0's training state."""
    if not context.is_distributed or context.is_main:
        return
    path = _rank_rng_path(Path(state_dir), context.rank)
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors = {"rng/torch": torch.get_rng_state(), **{f"rng/{k}": g.get_state() for k, g in generators.items()}}
    tensors["world_size"] = torch.tensor([context.world_size])
    tmp = path.with_name(f".{path.name}.tmp")
    save_file(tensors, str(tmp))
    os.replace(tmp, path)


def load_rank_generators(
    state_dir: str | os.PathLike, generators: dict[str, torch.Generator], context: DistributedContext, *,
    seed: int, step: int,
) -> None:
    """Ranks > 0 restore their generators (after ``load_training_state`` restored rank 0's).

    A rank without a saved state (the run resumes with more processes than it was saved with)
    re-seeds from ``(seed, rank, step)``: still distinct per rank, but not the original stream.
    """
    if not context.is_distributed or context.is_main:
        return
    path = _rank_rng_path(Path(state_dir), context.rank)
    if not path.exists():
        logger.warning("rank %d: no generator state in %s; re-seeding (resume is not bit-identical).",
                       context.rank, path)
        base = rank_seed(seed, context.rank) * 1_000_003 + int(step)
        torch.manual_seed(base)
        for i, gen in enumerate(generators.values()):
            gen.manual_seed(base + 7919 * (i + 1))
        return
    tensors = load_file(str(path))
    saved_world = int(tensors["world_size"][0])
    if saved_world != context.world_size:
        logger.warning("rank %d: generators saved at world size %d, resuming at %d.", context.rank, saved_world,
                       context.world_size)
    torch.set_rng_state(tensors["rng/torch"])
    for name, gen in generators.items():
        gen.set_state(tensors[f"rng/{name}"])


def export_module(module: nn.Module, context: DistributedContext | None, build: Callable[[], nn.Module]) -> nn.Module | None:
    """The trained module as a plain (unsharded) ``nn.Module`` on rank 0, ready for ``save_pretrained``.

    Args:
        module: the trained module (FSDP-sharded or not).
        context: the job's context.
        build: makes a fresh module of the same architecture (FSDP only: it receives the gathered weights).

    Returns:
        ``module`` itself without FSDP, on every rank; with FSDP a new module holding the full
        weights on rank 0 and ``None`` on the other ranks (the gather is collective: call it on all).
    """
    if context is None or context.strategy != "fsdp" or not context.is_distributed:
        return module
    from torch.distributed.checkpoint.state_dict import get_model_state_dict

    full = get_model_state_dict(module, options=_options(cpu_offload=True))
    if not context.is_main:
        return None
    plain = build()
    plain.load_state_dict(full)
    return plain.eval()
