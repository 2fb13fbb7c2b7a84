"""``torch.compile`` where it pays, eager where the compiler is unavailable.

:func:`maybe_compile` wraps a pure function (a loss forward, a sampling or decoding
path) in :class:`CompiledFunction`: the first call compiles it with TorchInductor
(a C++ compiler on the CPU); if compiling fails, because the platform has no
compiler, Dynamo does not support this Python, or the graph hits an unsupported
operation, a warning says so once and the function runs eagerly from then on,
with the same results. An error the eager function raises too is the caller's
and is raised as it is.

Compilation costs tens of seconds to minutes per input shape on a 2-core CPU
(cold; much less with TorchInductor's on-disk cache warm), and pays back after
thousands of calls: ``benchmarks/bench_training.py`` and ``benchmarks/bench_micro.py``
measure the compile time and the break-even. Hence every ``compile`` option is off
by default. Shapes are static (``dynamic=False``): a new batch size compiles again.

Examples:
    >>> import torch
    >>> square = maybe_compile(lambda x: x * x, enabled=False)
    >>> square(torch.tensor(3.0)).item()
    9.0
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import torch

__all__ = ["INFERENCE_OPTIONS", "CompiledFunction", "maybe_compile"]

logger = logging.getLogger(__name__)

#: TorchInductor options of the batch-1 inference paths (the flow policy's sampling, the decode in
#: ``LatentActionTransform``). Their graphs are hundreds of small kernels whose launch from Inductor's
#: Python wrapper is most of their time; ``cpp_wrapper`` launches them from generated C++ instead
#: (flow sampling 3.5 -> 2.0 ms, decode 0.50 -> 0.38 ms per call on one core: ``benchmarks/bench_inference.py``
#: rows "Python wrapper" vs the default; RESULTS section 3.7). It does not pay for training steps, which
#: are compute-bound (``cpu_small`` step 57.5 vs 57.1 ms), so the trainer compiles without it.
INFERENCE_OPTIONS: dict[str, Any] = {"cpp_wrapper": True}


class CompiledFunction:
    """A function compiled on first call, falling back to eager if compilation fails.

    Args:
        fn: the eager function (pure: no side effects a failed compiled call could leave half done).

    Keyword Args:
        dynamic: passed to :func:`torch.compile` (``False``: one graph per input shape).
        options: TorchInductor options (e.g. ``{"freezing": True}`` for frozen inference weights).
        compile_fn: the compiler, :func:`torch.compile` by default (a parameter for tests).

    Attributes:
        compiled: whether calls currently go through the compiled function.
    """

    def __init__(self, fn: Callable[..., Any], *, dynamic: bool = False, options: dict[str, Any] | None = None,
                 compile_fn: Callable[..., Callable[..., Any]] | None = None) -> None:
        self.fn = fn
        self._compiled: Callable[..., Any] | None = None
        try:
            self._compiled = (compile_fn or torch.compile)(fn, dynamic=dynamic, options=options)
        except Exception as err:  # noqa: BLE001 - any failure to set up the compiler means eager
            self._fallback(err)

    @property
    def compiled(self) -> bool:
        return self._compiled is not None

    def _fallback(self, err: BaseException) -> None:
        self._compiled = None
        logger.warning("torch.compile unavailable for %s (%s: %s); running it eagerly.",
                       getattr(self.fn, "__qualname__", self.fn), type(err).__name__, str(err).splitlines()[0][:200]
                       if str(err) else "")

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        if self._compiled is None:
            return self.fn(*args, **kwargs)
        try:
            return self._compiled(*args, **kwargs)
        except torch._dynamo.exc.TorchDynamoException as err:
            # A compiler failure (no C++ compiler, unsupported op) leaves eager working; an error of the
            # function itself happens again in the eager call below and propagates from there.
            self._fallback(err)
            return self.fn(*args, **kwargs)


def maybe_compile(fn: Callable[..., Any], *, enabled: bool, dynamic: bool = False) -> Callable[..., Any]:
    """``fn`` compiled with :class:`CompiledFunction` when ``enabled``, else ``fn`` itself.

    Args:
        fn: a pure function or module.
        enabled: compile or not (the ``compile`` option of the caller).
        dynamic: see :class:`CompiledFunction`.

    Returns:
        A callable with ``fn``'s signature and results.
    """
    return CompiledFunction(fn, dynamic=dynamic) if enabled else fn
