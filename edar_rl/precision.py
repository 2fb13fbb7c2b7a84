"""Mixed precision in one place: ``"fp32"`` (default) or ``"bf16"`` autocast with fp32 master weights.

``"bf16"`` runs the matrix products (linear layers, attention) under
:func:`torch.autocast` with ``dtype=torch.bfloat16`` on the CPU (oneDNN uses the
AMX-BF16 / AVX512-BF16 units where the CPU has them) or on CUDA. Parameters,
optimiser state, gradients and the residual stream stay fp32: autocast casts
a copy of each weight per call, a bf16 activation added to an fp32 residual is
promoted back to fp32, and the losses' reductions (``mse_loss``, ``sum``,
``mean`` of a difference with an fp32 target) run in fp32 under CPU and CUDA
autocast. So a ``"bf16"`` model saves the same fp32 checkpoint and can be
evaluated in either precision.

Where it pays: wide matrices (training batches, the ``paper`` preset) on a CPU
with bf16 matrix units. A CPU without AMX-BF16 or AVX512-BF16 computes bf16
products in emulation, slower than fp32 (a 1024² ``torch.mm`` on one core of such a
Xeon: 31 GFLOP/s in bf16 against 144 in fp32), so :func:`autocast` warns once there
(:func:`cpu_has_bf16_matmul`). For a batch-1 decode of a 128-wide model the per-call cast and oneDNN dispatch cost
more than the products save, which ``benchmarks/bench_transform.py`` and
``benchmarks/bench_micro.py`` measure; hence the option, off by default.

Examples:
    >>> import torch
    >>> layer = torch.nn.Linear(8, 8)
    >>> with autocast("bf16", device="cpu"):
    ...     y = layer(torch.randn(2, 8))
    >>> y.dtype, layer.weight.dtype
    (torch.bfloat16, torch.float32)
    >>> with autocast("fp32", device="cpu"):
    ...     layer(torch.randn(2, 8)).dtype
    torch.float32
"""

from __future__ import annotations

import contextlib
import functools
import logging
from typing import Literal, cast

import torch
from torch import nn

__all__ = ["PRECISIONS", "PRECISION_OPTIONS", "Precision", "PrecisionOption", "autocast", "check_precision",
           "resolve_precision", "cpu_has_bf16_matmul", "module_device"]

logger = logging.getLogger(__name__)

Precision = Literal["fp32", "bf16"]
PRECISIONS: tuple[Precision, ...] = ("fp32", "bf16")
#: A precision option of the entry points: a :data:`Precision`, or ``"auto"`` (:func:`resolve_precision`).
PrecisionOption = Literal["auto", "fp32", "bf16"]
PRECISION_OPTIONS: tuple[str, ...] = ("auto", *PRECISIONS)


def check_precision(precision: str) -> Precision:
    """Validates a precision name (e.g. from a config).

    Args:
        precision: ``"fp32"`` or ``"bf16"``.

    Returns:
        The name, typed.

    Raises:
        ValueError: for any other name.
    """
    if precision not in PRECISIONS:
        raise ValueError(
            f"precision must be one of {PRECISIONS}, got {precision!r}; set it to 'fp32' (exact, default) "
            "or 'bf16' (bfloat16 autocast, fp32 weights)."
        )
    return cast(Precision, precision)


def resolve_precision(precision: str, device: torch.device | str) -> Precision:
    """A precision option on ``device``: ``"auto"`` is ``"bf16"`` on a CUDA device with bf16 support, else ``"fp32"``.

    On the CPU ``"auto"`` stays fp32: bf16 pays there only on CPUs with bf16 matrix units, and only for
    wide matrices (see the module docstring); ask for it explicitly.

    Args:
        precision: ``"auto"``, ``"fp32"`` or ``"bf16"``.
        device: where the computation runs.

    Raises:
        ValueError: for any other name.
    """
    if precision == "auto":
        cuda = torch.device(device).type == "cuda"
        return "bf16" if cuda and torch.cuda.is_bf16_supported() else "fp32"
    return check_precision(precision)


def module_device(module: nn.Module) -> torch.device:
    """The device of a module's first parameter or buffer (CPU for a module with neither).

    Args:
        module: any module.

    Returns:
        Its device (read from a parameter or buffer: modules keep no device attribute, which
        would go stale after ``.to()``).
    """
    for tensor in (*module.parameters(), *module.buffers()):
        return tensor.device
    return torch.device("cpu")


@functools.cache
def cpu_has_bf16_matmul() -> bool:
    """Whether this CPU multiplies bf16 matrices in hardware (AMX-BF16 tiles or AVX512-BF16).

    Read through PyTorch's own CPU-capability checks (the ones oneDNN's kernel choice follows);
    ``True`` when this PyTorch cannot tell, so that nothing warns on a guess.
    """
    checks = [getattr(torch.cpu, name, None) for name in ("_is_amx_tile_supported", "_is_avx512_bf16_supported")]
    if not all(callable(check) for check in checks):
        return True
    return any(check() for check in checks)


_warned_emulated_bf16 = False


def _warn_if_emulated_bf16() -> None:
    global _warned_emulated_bf16
    if _warned_emulated_bf16 or cpu_has_bf16_matmul():
        return
    _warned_emulated_bf16 = True
    logger.warning(
        "precision='bf16' on a CPU without bf16 matrix units (neither AMX-BF16 nor AVX512-BF16; `lscpu` lists "
        "its flags): bf16 products are emulated here and run several times slower than fp32. Use "
        "precision='fp32' on this machine (bf16 pays on CPUs with amx_bf16 or avx512_bf16, and on CUDA)."
    )


def autocast(precision: str, *, device: torch.device | str = "cpu") -> contextlib.AbstractContextManager:
    """The context a forward pass of ``precision`` runs under.

    Args:
        precision: ``"fp32"`` (no-op context) or ``"bf16"``.
        device: where the computation runs (its type picks the autocast backend).

    Returns:
        A context manager.

    Raises:
        ValueError: for an unknown precision, or ``"bf16"`` on a device type other than CPU or CUDA.
    """
    if check_precision(precision) == "fp32":
        return contextlib.nullcontext()
    device_type = torch.device(device).type
    if device_type not in ("cpu", "cuda"):
        raise ValueError(
            f"precision='bf16' autocasts on 'cpu' or 'cuda', not on {device_type!r}; use precision='fp32' there."
        )
    if device_type == "cpu":
        _warn_if_emulated_bf16()
    return torch.autocast(device_type=device_type, dtype=torch.bfloat16)
