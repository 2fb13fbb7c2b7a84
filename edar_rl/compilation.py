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

The batch-1 inference paths (the flow policy's sampling, the decode in ``LatentActionTransform``)
go further: :class:`AheadOfTimeModule` exports the path with :func:`torch.export.export` and
compiles it with AOTInductor into a runner that is called without Dynamo's guards or Python
wrapper (most of a compiled call at this size), bound to the module's live weights;
:class:`CompiledFunction` is its fallback.

Examples:
    >>> import torch
    >>> square = maybe_compile(lambda x: x * x, enabled=False)
    >>> square(torch.tensor(3.0)).item()
    9.0
"""

from __future__ import annotations

import dataclasses
import logging
import os
import tempfile
import warnings
from collections.abc import Callable
from typing import Any, Literal

import torch
from torch.utils import _pytree as pytree

from edar_rl.modules.blocks import explicit_attention

__all__ = ["INFERENCE_OPTIONS", "SMALL_GEMM_OPTIONS", "AheadOfTimeModule", "CompileMode", "CompiledFunction",
           "TrainingCompile", "check_compile", "compile_ahead_of_time", "compiled_cache", "maybe_compile",
           "resolve_training_compile"]

logger = logging.getLogger(__name__)

#: The ``compile`` option of the inference paths: ``False`` (eager), ``True`` (``torch.compile``: seconds
#: to compile with TorchInductor's cache warm) or ``"aot"`` (:class:`AheadOfTimeModule`: tens of seconds
#: per shape, every time, for the fastest calls: long collection runs, deployment).
CompileMode = bool | Literal["aot"]


def check_compile(compile: CompileMode) -> CompileMode:
    """Validates a ``compile`` option (see :data:`CompileMode`) and returns it.

    Raises:
        ValueError: for anything else, saying what is accepted.
    """
    if isinstance(compile, bool) or compile == "aot":
        return compile
    raise ValueError(f"compile must be False, True (torch.compile) or 'aot' (ahead of time, AOTInductor); "
                     f"got {compile!r}.")


#: The ``compile`` option of a training step: ``False``, ``True`` or ``"auto"`` (:func:`resolve_training_compile`).
TrainingCompile = bool | Literal["auto"]


def resolve_training_compile(compile: TrainingCompile, device: torch.device | str) -> bool:
    """Whether a training step on ``device`` compiles: ``"auto"`` compiles on CUDA, not on the CPU.

    On a GPU a compiled step fuses the element-wise work between the matrix products (norms,
    activations, the loss), whose kernel launches dominate an eager step of a model this size, and the
    compilation (a minute or two) is paid back within the first thousand steps of a 100k-step recipe;
    on a 2-core CPU it costs more than it saves on short runs (RESULTS section 3.1).

    Raises:
        ValueError: anything but a bool or ``"auto"``.
    """
    if compile == "auto":
        return torch.device(device).type == "cuda"
    if isinstance(compile, bool):
        return compile
    raise ValueError(f"compile must be false, true or 'auto' (compile on CUDA) for training, got {compile!r}.")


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



#: TorchInductor options for an ahead-of-time runner of small matmuls (the EDAR decode): ``max_autotune`` with
#: the ``CPP`` GEMM backend times Inductor's generated small-matrix kernels against the ATen (MKL/oneDNN) call
#: for every matmul shape and keeps the faster. At batch 1 the generated kernel usually wins (a 12 x 96 x 96
#: linear 6.9 vs 10.4 us; the decode 240 -> 141 us with :func:`~edar_rl.modules.blocks.explicit_attention`), but
#: each candidate is a C++ compilation: the decode compiles in ~25 s instead of ~9 s, and the flow sampling,
#: with many more shapes, in ~175 s instead of ~34 s for no gain (``benchmarks/bench_inference.py --alone``),
#: so it runs without. (The last two keep the autotuning tables off stderr.)
SMALL_GEMM_OPTIONS: dict[str, Any] = {"max_autotune": True, "max_autotune_gemm_backends": "CPP,ATEN",
                                      "autotune_num_choices_displayed": 0, "max_autotune_report_choices_stats": False}


def compile_ahead_of_time(module: torch.nn.Module, example_inputs: tuple[torch.Tensor, ...], *,
                          options: dict[str, Any] | None = None) -> Any:
    """``module`` exported for ``example_inputs``' shapes and compiled ahead of time by AOTInductor.

    :func:`torch.export.export` captures the whole forward as one graph, AOTInductor compiles it
    into a shared library, and the loaded runner is returned; it holds a copy of the weights
    (:class:`AheadOfTimeModule` binds it to the live ones). The package is written to a temporary
    directory and removed once loaded: nothing is read back from a file a user may have received.

    Args:
        module: the module to compile, in the mode it will run in (``eval()``).
        example_inputs: positional inputs with the shapes, dtypes and device of every later call.

    Keyword Args:
        options: TorchInductor options (e.g. :data:`SMALL_GEMM_OPTIONS`).

    Returns:
        The loaded runner (:class:`torch._inductor.package.package.AOTICompiledModel`): called with
        the same positional tensors, it returns what ``module`` returns.

    Raises:
        Exception: whatever export or compilation raises (no C++ compiler, an untraceable forward).
    """
    with torch.no_grad(), warnings.catch_warnings(), explicit_attention():
        # torch's own pytree deprecation, raised inside export: nothing a caller can act on
        warnings.filterwarnings("ignore", message=r".*LeafSpec.*", category=FutureWarning)
        # and autotuning's own use of TypedStorage (torch 2.13)
        warnings.filterwarnings("ignore", message=r"TypedStorage is deprecated", category=UserWarning)
        program = torch.export.export(module, example_inputs)
        with tempfile.TemporaryDirectory(prefix="edar_rl_aoti_") as tmp:
            path = torch._inductor.aoti_compile_and_package(
                program, package_path=os.path.join(tmp, "model.pt2"), inductor_configs=options or {})
            return torch._inductor.aoti_load_package(path)


def _direct_call(runner: Any, num_inputs: int) -> Callable[..., Any]:
    """``runner`` called without its per-call treespec parsing, where its loader allows it.

    ``AOTICompiledModel.__call__`` parses its input and output treespecs from JSON on every call
    (~35 us of a ~215 us decode on one core); for a forward of positional tensors the flattened
    inputs are those tensors, so the loader can be called with them and the output spec parsed once.
    """
    loader = getattr(runner, "loader", None)
    try:
        in_spec, out_spec = (pytree.treespec_loads(spec) for spec in loader.get_call_spec())
    except Exception:  # noqa: BLE001 - another runner type (a test double, a later torch): its own call
        return runner
    if in_spec.num_leaves != num_inputs:
        return runner
    run = loader.boxed_run
    if out_spec.is_leaf():
        return lambda *inputs: run(list(inputs))[0]
    return lambda *inputs: pytree.tree_unflatten(run(list(inputs)), out_spec)


@dataclasses.dataclass
class _BoundRunner:
    # A compiled runner and the module tensors it reads: (owner's tensor table, name), FQN, the tensor
    # bound (kept: the runner reads its storage) and that storage's pointer, per constant; ``call`` runs it.
    runner: Any
    tables: list[tuple[dict, str]]
    fqns: list[str]
    held: list[torch.Tensor]
    pointers: list[int]
    call: Callable[..., Any]


class AheadOfTimeModule:
    """A module's forward compiled by AOTInductor once per input signature, reading the module's live weights.

    For batch-1 inference of a small model most of a ``torch.compile`` call is not the graph: Dynamo's
    guard evaluation and the wrapper around the compiled code cost ~0.15 ms per call on one core of
    the development machine, as much as the EDAR decode itself. An ahead-of-time runner is the
    generated C++ alone, called straight through its loader (``benchmarks/bench_inference.py``;
    RESULTS §3.7). The runner is bound to the module's own parameter and buffer
    tensors (``load_constants(user_managed=True)``), so in-place updates (an optimizer step,
    ``load_state_dict``) are seen as in eager; a tensor replaced by another of the same shape is
    re-bound, one of another shape or dtype compiles again.

    Shapes are static: each new signature (shapes, dtypes, device of the inputs) compiles once per
    process (on a 2-core CPU ~25 s for the decode with :data:`SMALL_GEMM_OPTIONS`, ~35 s for the flow
    sampling). Where
    export or compilation fails, a warning says so once and every later call goes to ``fallback``.

    Args:
        module: the module to run, in the mode it will run in (its ``forward`` takes positional
            tensors only; the mode is captured when a signature compiles).

    Keyword Args:
        fallback: called with the same inputs when ahead-of-time compilation is unavailable.
        name: what the warning calls it.
        options: TorchInductor options.
    """

    def __init__(self, module: torch.nn.Module, *, fallback: Callable[..., Any], name: str,
                 options: dict[str, Any] | None = None) -> None:
        self.module = module
        self.fallback = fallback
        self.name = name
        self.options = options
        self.failed = False
        self._runners: dict[tuple, _BoundRunner] = {}

    def __call__(self, *inputs: torch.Tensor) -> Any:
        if self.failed:
            return self.fallback(*inputs)
        inputs = tuple(x.contiguous() for x in inputs)  # the runner assumes the example's (contiguous) layout
        signature = tuple((x.shape, x.dtype, x.device) for x in inputs)
        entry = self._runners.get(signature)
        if entry is None:
            try:
                entry = self._runners[signature] = self._compile(inputs)
            except Exception as err:  # noqa: BLE001 - no C++ compiler, an untraceable forward: fall back
                self.failed = True
                logger.warning("Ahead-of-time compilation of %s failed (%s: %s); running it through the fallback.",
                               self.name, type(err).__name__, str(err).splitlines()[0][:200] if str(err) else "")
                return self.fallback(*inputs)
        # the module's tensors by storage (~10 us for a few dozen): an in-place update keeps it, while
        # replaced weights (``p.data = ...``, ``.to(dtype)``) would leave the runner on the old ones
        if any(table[key].data_ptr() != ptr for (table, key), ptr in zip(entry.tables, entry.pointers)):
            entry = self._runners[signature] = self._rebind(entry, inputs)
        return entry.call(*inputs)

    def _compile(self, inputs: tuple[torch.Tensor, ...]) -> _BoundRunner:
        runner = compile_ahead_of_time(self.module, inputs, options=self.options)
        tables, fqns = [], []
        for fqn in runner.get_constant_fqns():
            owner_path, _, key = fqn.rpartition(".")
            owner = self.module.get_submodule(owner_path)
            for table in (owner._parameters, owner._buffers):
                if table.get(key) is not None:
                    tables.append((table, key))
                    fqns.append(fqn)
        return self._bind(runner, tables, fqns, _direct_call(runner, len(inputs)))

    @staticmethod
    def _bind(runner: Any, tables: list[tuple[dict, str]], fqns: list[str], call: Callable[..., Any]) -> _BoundRunner:
        held = [table[key].detach() for table, key in tables]
        runner.load_constants(dict(zip(fqns, held)), check_full_update=False, user_managed=True)
        return _BoundRunner(runner, tables, fqns, held, [t.data_ptr() for t in held], call)

    def _rebind(self, entry: _BoundRunner, inputs: tuple[torch.Tensor, ...]) -> _BoundRunner:
        new = [table[key] for table, key in entry.tables]
        if all(a.shape == b.shape and a.dtype == b.dtype and a.device == b.device for a, b in zip(entry.held, new)):
            return self._bind(entry.runner, entry.tables, entry.fqns, entry.call)
        return self._compile(inputs)


class _CompiledCache(dict):
    # Compiled runners are process-local: a pickled or copied model (ParallelEnv workers, deepcopy)
    # carries an empty cache and compiles again where it runs.
    def __reduce__(self) -> tuple:
        return (type(self), ())

    def __deepcopy__(self, memo: dict) -> _CompiledCache:
        return type(self)()


def compiled_cache(module: torch.nn.Module) -> dict:
    """The compiled inference paths of ``module``, kept on it (they live and die with the model).

    Stored in the instance's ``__dict__``, outside parameters, buffers and ``state_dict``; it pickles
    and deep-copies as empty.
    """
    cache = module.__dict__.get("_compiled_inference")
    if cache is None:
        cache = module.__dict__["_compiled_inference"] = _CompiledCache()
    return cache
