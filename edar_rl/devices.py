"""Where a run computes: the ``device`` option of every command and entry point, resolved in one place.

Every ``edar-rl`` command and Python entry point takes ``device=``:

* ``"auto"`` (the default): the current CUDA device when ``torch.cuda.is_available()``, else the CPU;
* ``"cpu"``;
* ``"cuda"`` (the current CUDA device) or ``"cuda:N"``, refused in one line where CUDA is missing or
  ``N`` is out of range (:func:`resolve_device`).

The simulators always run on the CPU; what moves is the model and what it reads: parameters and
buffers (the normalisation statistics stored as buffers, the frozen encoders), the batches and the
tables a step indexes (stage 2's latent targets and instruction embeddings). Batches travel from
pinned memory with ``non_blocking`` copies (:func:`to_device`), so a step does not wait on its input.
On CUDA the trainer also uses the fused AdamW kernel (:func:`fused_optimizer`) and TF32 matmuls for
the fp32 products that bf16 autocast leaves (:func:`prepare_device`); ``precision="auto"`` is bf16
there (:func:`edar_rl.precision.resolve_precision`).

Modules keep no device attribute (STYLE.md §13): the device of a model is read from its parameters
(:func:`edar_rl.precision.module_device`), and objects that are not modules (an
:class:`~edar_rl.agent.Agent`) read it from the model they hold.

Evaluation workers on one GPU share it (each worker process holds its own CUDA context, a few hundred
MB); on a machine with several GPUs, ``"cuda"`` in worker ``i`` is GPU ``i % device_count`` once the
worker called :func:`assign_worker_gpu`. ``device=cpu`` keeps the policy of every worker on the CPU.

Examples:
    >>> resolve_device("cpu")
    device(type='cpu')
    >>> check_device_name("cuda:1")
    'cuda:1'
"""

from __future__ import annotations

import logging
import re
from typing import Any

import torch
from tensordict import TensorDictBase

from edar_rl.errors import UserValueError

__all__ = [
    "DeviceLike",
    "DEVICE_NAMES",
    "check_device_name",
    "resolve_device",
    "to_device",
    "fused_optimizer",
    "prepare_device",
    "collector_devices",
    "assign_worker_gpu",
    "cuda_facts",
]

logger = logging.getLogger(__name__)

#: A ``device`` option: ``"auto"``, ``"cpu"``, ``"cuda"``, ``"cuda:N"``, a :class:`torch.device`, or
#: ``None`` (``"auto"``).
DeviceLike = str | torch.device | None

#: What a config's ``device`` accepts, as written in messages.
DEVICE_NAMES = "auto, cpu, cuda or cuda:N"

_NAME = re.compile(r"^(auto|cpu|cuda(:\d+)?)$")


def check_device_name(name: Any) -> str:
    """Checks the spelling of a ``device`` option (not whether this machine has that device).

    Args:
        name: the option's value (e.g. from a config).

    Returns:
        The name, lower-cased.

    Raises:
        UserValueError: anything but ``auto``, ``cpu``, ``cuda`` or ``cuda:N``.
    """
    text = str(name).strip().lower()
    if not _NAME.match(text):
        raise UserValueError(f"device={name!r} is not a device", hint=f"write {DEVICE_NAMES}")
    return text


def _cuda(index: int | None, name: str) -> torch.device:
    if not torch.cuda.is_available():
        raise UserValueError(f"device={name} but torch.cuda.is_available() is False",
                             hint="install a CUDA build of torch, or use device=cpu")
    count = torch.cuda.device_count()
    if index is None:
        return torch.device("cuda", torch.cuda.current_device())
    if not 0 <= index < count:
        raise UserValueError(f"device={name} but this machine has {count} CUDA device(s) (cuda:0..cuda:{count - 1})",
                             hint="pick one of them, or write device=cuda")
    return torch.device("cuda", index)


def resolve_device(device: DeviceLike = "auto") -> torch.device:
    """The :class:`torch.device` a ``device`` option names on this machine.

    Args:
        device: ``"auto"`` / ``None`` (CUDA when available, else the CPU), ``"cpu"``, ``"cuda"``,
            ``"cuda:N"``, or a :class:`torch.device` (taken as given unless it is a CUDA device, which
            is checked like its name; ``meta`` is how the tests check that nothing is left behind).

    Returns:
        The device; a CUDA device always carries its index (``cuda:0``, not ``cuda``), so that it
        compares equal to the device of a tensor placed there.

    Raises:
        UserValueError: a name that is not a device, ``cuda`` without CUDA, or an index past the
            machine's devices.
    """
    if isinstance(device, torch.device):
        return _cuda(device.index, str(device)) if device.type == "cuda" else device
    name = "auto" if device is None else check_device_name(device)
    if name == "auto":
        return _cuda(None, "auto") if torch.cuda.is_available() else torch.device("cpu")
    if name == "cpu":
        return torch.device("cpu")
    _, _, index = name.partition(":")
    return _cuda(int(index) if index else None, name)


def to_device(data: Any, device: torch.device) -> Any:
    """A batch (tensor or TensorDict) on ``device``: pinned and copied ``non_blocking`` to a GPU.

    On the CPU the batch is returned as it is (no copy). Anything that is neither a tensor nor a
    TensorDict is returned unchanged (its producer places it).

    Args:
        data: the batch.
        device: where the step runs.

    Returns:
        The batch on ``device``.
    """
    if device.type == "cpu" or not isinstance(data, (torch.Tensor, TensorDictBase)):
        return data
    if device.type == "cuda":
        # page-locked host memory lets the copy run asynchronously beside the previous step's kernels
        if _on_cpu(data):
            data = data.pin_memory()
        return data.to(device, non_blocking=True)
    return data.to(device)


def _on_cpu(data: torch.Tensor | TensorDictBase) -> bool:
    if isinstance(data, torch.Tensor) or data.device is not None:
        return data.device.type == "cpu"
    # leaves without a device (non-tensor data) travel with the tensordict
    return all(getattr(leaf, "device", None) is None or leaf.device.type == "cpu" for leaf in data.values(True, True))


def fused_optimizer(device: torch.device) -> bool | None:
    """The ``fused=`` of an Adam/AdamW on ``device``: ``True`` on CUDA, ``None`` (torch's default) elsewhere.

    The fused kernel updates every parameter in one launch, which on a GPU replaces hundreds of small
    kernels per step. On the CPU the caller's own choice stands (stage 1 fuses there too, stage 2 keeps
    the loop its CPU figures were measured with).
    """
    return True if device.type == "cuda" else None


def prepare_device(device: torch.device) -> torch.device:
    """Set a process up for computing on ``device``; returns it.

    On CUDA: makes it the current device (so that ``"cuda"`` and kernels without an explicit index go
    there) and allows TF32 for fp32 matrix products (``torch.set_float32_matmul_precision("high")``:
    10-bit mantissa products with fp32 accumulation on Ampere and later, the fp32 products bf16
    autocast leaves; set ``"highest"`` yourself afterwards for exact fp32). A no-op elsewhere.
    """
    if device.type == "cuda":
        torch.cuda.set_device(device)
        torch.set_float32_matmul_precision("high")
    return device


def collector_devices(policy_device: torch.device) -> dict[str, torch.device]:
    """The device arguments of a TorchRL ``Collector`` whose policy is on ``policy_device`` and env on the CPU.

    ``{}`` for a CPU policy (the collector's defaults, as before devices were an option); otherwise the
    policy's device, and the CPU for the env and the collected data: the collector copies each
    observation to the policy and its action back, and the batches it yields stay in host memory for
    the replay buffers.
    """
    if policy_device.type == "cpu":
        return {}
    cpu = torch.device("cpu")
    return {"policy_device": policy_device, "env_device": cpu, "storing_device": cpu}


def assign_worker_gpu(worker_index: int) -> None:
    """Spread evaluation workers over a machine's GPUs: worker ``i`` on GPU ``i % device_count``.

    Called at the start of a worker process; a no-op without CUDA or with one GPU (every worker then
    shares it). The device of ``"cuda"`` / ``"auto"`` in that process is the one set here.
    """
    if torch.cuda.is_available() and torch.cuda.device_count() > 1:
        torch.cuda.set_device(int(worker_index) % torch.cuda.device_count())


def cuda_facts() -> dict[str, Any]:
    """What this process sees of CUDA, for reports: versions, devices, bf16 support (empty devices without CUDA)."""
    facts: dict[str, Any] = {"torch": torch.__version__, "cuda_build": torch.version.cuda,
                             "cuda_available": torch.cuda.is_available(), "devices": []}
    if not torch.cuda.is_available():
        return facts
    facts["cudnn"] = torch.backends.cudnn.version()
    facts["bf16_supported"] = bool(torch.cuda.is_bf16_supported())
    for i in range(torch.cuda.device_count()):
        p = torch.cuda.get_device_properties(i)
        facts["devices"].append({"index": i, "name": p.name, "capability": f"{p.major}.{p.minor}",
                                 "memory_gib": round(p.total_memory / 2**30, 1),
                                 "multiprocessors": p.multi_processor_count})
    return facts
