"""The first thing to run on a GPU machine: does the project train, sample and evaluate there, and how fast.

Command::

    pip install -e ".[metaworld]"                      # the evaluation needs Meta-World; the rest only `pip install -e .`
    python benchmarks/gpu_check.py                     # device auto: sized for <= 5 min on one H100
    python benchmarks/gpu_check.py --compile           # + the compiled stage-1 step (its compilation: a minute or two)
    python benchmarks/gpu_check.py --device cpu --toy  # the same checks at toy sizes (CI; < 1 min on 2 cores)

Sections, each recorded with its status (``ok`` / ``failed`` / ``skipped``) and, when it failed, its
traceback; a failure does not stop the sections after it:

1. **environment**: GPU name, memory and compute capability, driver (``nvidia-smi``), torch / CUDA /
   cuDNN versions, bf16 support, the card's dense bf16 peak (:data:`BF16_PEAK_TFLOPS`, or
   ``--peak-tflops``), edar_rl's git revision;
2. **stage 1**: the paper preset's EDAR step (8+8 layers of width 512; ``+paper=metaworld
   context=images``' shapes: chunks of 16 x 4, 8 context tokens of width 112) at the paper's batch of
   64, in fp32 and bf16 (and compiled with ``--compile``), through :meth:`edar_rl.trainer.Trainer.step`
   (batch copied from pinned memory, loss, backward, fused Adam): ms/step, samples/s, the model FLOPs
   of forward + backward (``torch.utils.flop_counter``) per second and their share of the card's bf16
   peak (model FLOP utilisation, MFU; fp32 rows too, against the same bf16 peak);
3. **stage 2**: the paper-size flow policy's step (8 blocks of width 512, flow-matching loss, fused
   AdamW) at batch 64, fp32 and bf16;
4. **inference**: batch-1 latency of the flow sampling (10 Euler steps) and of EDAR's decode of 8
   actions, fp32 and bf16, the GPU synchronised after each call;
5. **pipeline**: ``train_edar`` and ``train_policy`` through the library entry points with
   ``device=`` on a synthetic Meta-World-shaped dataset (a few steps, the ``cpu_small`` presets), then
   ``Agent.from_pretrained(device=...)``; every parameter must be on the device;
6. **evaluation**: 10 Meta-World episodes (``reach-v3``) of that agent with the policy and the
   decoder on the device (``--eval-workers`` processes sharing it; the simulator on the CPU): wall
   time, episodes/s and policy steps/s. The agent is untrained, so its success rate means nothing.
   Skipped, not failed, where Meta-World is not installed.

Writes ``results.json`` and ``results.md`` into ``--out`` (default
``benchmarks/results/gpu_check/<device name>``) and exits with status 1 if any section failed.
``--toy`` shrinks every size (tiny presets, batch 8, a few steps, 2 short episodes) so the script runs in
CI on the CPU; its figures are not measurements of anything.
"""

from __future__ import annotations

import argparse
import json
import platform
import re
import statistics
import subprocess
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict
from torch.utils.flop_counter import FlopCounterMode

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.bench_training import synthetic_batch  # noqa: E402
from edar_rl import keys as K  # noqa: E402
from edar_rl.devices import cuda_facts, prepare_device, resolve_device  # noqa: E402
from edar_rl.precision import autocast  # noqa: E402

__all__ = ["BF16_PEAK_TFLOPS", "bf16_peak_tflops", "run_checks", "markdown", "main"]

ROOT = Path(__file__).resolve().parents[1]

#: Dense bf16 tensor-core peaks (TFLOP/s, no sparsity) from NVIDIA's data sheets, by a pattern of
#: ``torch.cuda.get_device_name()``; first match wins. Pass ``--peak-tflops`` for any other card.
BF16_PEAK_TFLOPS: tuple[tuple[str, float], ...] = (
    (r"H200", 989.4),
    (r"GH200", 989.4),
    (r"H100.*PCIe", 756.0),
    (r"H100.*NVL", 835.0),
    (r"H100", 989.4),  # SXM5 ("NVIDIA H100 80GB HBM3")
    (r"A100", 312.0),
    (r"L40S", 362.1),
    (r"\bL4\b", 121.0),
    (r"\bA10\b", 125.0),
)

#: The sections, in order (``--inject-failure`` takes one of these names).
SECTIONS = ("environment", "stage1", "stage2", "inference", "pipeline", "evaluation")


class Skipped(Exception):
    """A section that cannot run here (a missing optional dependency): recorded as ``skipped``, not failed."""


class InjectedFailure(RuntimeError):
    """``--inject-failure``: the failure path of the script, exercised by its test."""


def bf16_peak_tflops(name: str) -> float | None:
    """The dense bf16 peak of a GPU by its name (:data:`BF16_PEAK_TFLOPS`), ``None`` when unknown."""
    for pattern, peak in BF16_PEAK_TFLOPS:
        if re.search(pattern, name):
            return peak
    return None


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _timed(fn: Callable[[], Any], device: torch.device, *, calls: int, warmup: int) -> list[float]:
    """Seconds per call of ``fn`` (the device synchronised after each), after ``warmup`` untimed calls."""
    for _ in range(warmup):
        fn()
    _sync(device)
    times = []
    for _ in range(calls):
        t0 = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t0)
    return times


def _git_revision() -> str:
    from edar_rl.checkpoint import git_revision

    return git_revision()


def _nvidia_smi() -> dict[str, str]:
    try:
        out = subprocess.run(["nvidia-smi", "--query-gpu=name,driver_version,memory.total", "--format=csv,noheader"],
                             capture_output=True, text=True, timeout=20, check=True).stdout.strip().splitlines()
    except (OSError, subprocess.SubprocessError):
        return {}
    name, driver, memory = (part.strip() for part in out[0].split(","))
    return {"name": name, "driver": driver, "memory": memory}


# -- the sections ---------------------------------------------------------------------------------
def environment(device: torch.device, opts: argparse.Namespace) -> dict[str, Any]:
    """Versions and the card's facts (and the bf16 peak the MFU figures are taken against)."""
    facts = cuda_facts()
    gpu = facts["devices"][device.index] if device.type == "cuda" else None
    peak = opts.peak_tflops if opts.peak_tflops else (bf16_peak_tflops(gpu["name"]) if gpu else None)
    return {"device": str(device), "gpu": gpu, "nvidia_smi": _nvidia_smi() if gpu else {},
            "python": platform.python_version(), "platform": platform.platform(), "torch": torch.__version__,
            "cuda_build": facts["cuda_build"], "cudnn": facts.get("cudnn"), "bf16_supported": facts.get("bf16_supported"),
            "float32_matmul_precision": torch.get_float32_matmul_precision(), "cpu_threads": torch.get_num_threads(),
            "bf16_peak_tflops": peak, "edar_rl_git": _git_revision()}


def _sizes(opts: argparse.Namespace) -> dict[str, Any]:
    if opts.toy:
        return {"preset": "cpu_tiny", "batch": 8, "steps": 3, "warmup": 1, "calls": 5}
    return {"preset": "paper", "batch": opts.batch_size, "steps": opts.steps, "warmup": 3, "calls": 50}


#: ``+paper=metaworld context=images``: chunks of 16 x 4, two views x 2x2 EfficientNet tokens of width 112
CHUNK, ACTION_DIM, CONTEXT = 16, 4, (8, 112)
STATE_DIM, INSTRUCTION_DIM, NUM_LATENT, LATENT_DIM = 4, 64, 4, 4


def _stage2_batch(batch: int, gen: torch.Generator) -> TensorDict:
    n, d = CONTEXT
    return TensorDict({
        K.LATENT_KEY: torch.randn(batch, NUM_LATENT, LATENT_DIM, generator=gen),
        K.ACTION_IS_PAD_KEY: torch.zeros(batch, CHUNK, dtype=torch.bool),
        K.VISUAL_TOKENS_KEY: torch.randn(batch, n, d, generator=gen),
        K.STATE_NORM_KEY: torch.randn(batch, STATE_DIM, generator=gen),
        K.INSTRUCTION_EMBEDDING_KEY: torch.randn(batch, INSTRUCTION_DIM, generator=gen),
    }, batch_size=[batch])


def _edar(preset: str):
    from edar_rl.modules import EDAR, EDARConfig

    n, d = CONTEXT
    return EDAR(EDARConfig.from_preset(preset, action_dim=ACTION_DIM, chunk_size=CHUNK, context_dim=d,
                                       num_context_tokens=n, latent_dim=LATENT_DIM, num_latent_tokens=NUM_LATENT))


def _policy(preset: str):
    from edar_rl.policies import FlowBackboneConfig, LatentFlowPolicy

    n, d = CONTEXT
    cfg = FlowBackboneConfig.from_preset(preset, num_tokens=NUM_LATENT, token_dim=LATENT_DIM, context_dim=d,
                                         num_context_tokens=n, state_dim=STATE_DIM, instruction_dim=INSTRUCTION_DIM)
    return LatentFlowPolicy(cfg)


def _step_row(name: str, build: Callable[[], tuple[Any, Any, Any]], batch: TensorDict, device: torch.device,
              sizes: dict[str, Any], peak: float | None, *, precision: str, compile: bool, tmp: Path) -> dict[str, Any]:
    """Time ``Trainer.step`` of ``build() -> (model, loss, optimizer)``; count one step's model FLOPs."""
    from edar_rl.trainer import Trainer

    torch.manual_seed(0)
    model, loss_fn, optim = build()
    trainer = Trainer(model=model, loss_fn=loss_fn, optimizer=optim, next_batch=lambda: batch, steps=1,
                      out_dir=tmp / name.replace(" ", "_"), progress=False, precision=precision, compile=compile,
                      device=device)
    t0 = time.perf_counter()
    trainer.step(batch)  # the first step: allocation, cuBLAS heuristics, (compilation)
    _sync(device)
    first = time.perf_counter() - t0
    with FlopCounterMode(display=False) as counter:
        on_device = batch.to(device)
        with autocast(trainer.precision, device=device):
            out = loss_fn(on_device)
        sum(v.float() for k, v in out.items() if k.startswith("loss_")).backward()
    optim.zero_grad(set_to_none=True)
    flops = counter.get_total_flops()
    times = _timed(lambda: trainer.step(batch), device, calls=sizes["steps"], warmup=sizes["warmup"])
    median = statistics.median(times)
    row = {"name": name, "precision": trainer.precision, "compiled": trainer.compile, "batch": batch.batch_size[0],
           "parameters": sum(p.numel() for p in model.parameters()), "ms_per_step": 1e3 * median,
           "ms_per_step_min": 1e3 * min(times), "samples_per_s": batch.batch_size[0] / median,
           "first_step_s": first, "gflop_per_step": flops / 1e9, "tflops": flops / median / 1e12,
           "mfu": None if not peak else flops / median / (peak * 1e12), "steps_timed": len(times)}
    assert all(p.device == device for p in model.parameters()), "parameters left the device"
    return row


def stage1(device: torch.device, opts: argparse.Namespace, peak: float | None, tmp: Path) -> dict[str, Any]:
    """The paper preset's EDAR step, fp32 and bf16 (and compiled bf16 with ``--compile``)."""
    from edar_rl.objectives import EDARLoss, make_edar_optimizer

    sizes = _sizes(opts)
    batch = synthetic_batch(sizes["batch"], CHUNK, ACTION_DIM, CONTEXT, torch.Generator().manual_seed(0))

    def build():
        edar = _edar(sizes["preset"]).to(device)
        loss = EDARLoss(edar, effect_weight=0.2)
        optim, _ = make_edar_optimizer(edar, total_steps=100_000, lr=1e-4, final_lr=1e-5)
        return edar, loss, optim

    variants = [("fp32", False), ("bf16", False)] + ([("bf16", True)] if opts.compile else [])
    rows = [_step_row(f"stage 1 {p}{' compiled' if c else ''}", build, batch, device, sizes, peak, precision=p,
                      compile=c, tmp=tmp) for p, c in variants]
    return {"preset": sizes["preset"], "rows": rows}


def stage2(device: torch.device, opts: argparse.Namespace, peak: float | None, tmp: Path) -> dict[str, Any]:
    """The paper-size flow policy's step, fp32 and bf16."""
    from edar_rl.devices import fused_optimizer
    from edar_rl.objectives.flow_matching import FlowMatchingLoss

    sizes = _sizes(opts)
    batch = _stage2_batch(sizes["batch"], torch.Generator().manual_seed(1))

    def build():
        policy = _policy(sizes["preset"]).to(device)
        loss = FlowMatchingLoss(policy)
        loss.set_keys(target=K.LATENT_KEY, state=K.STATE_NORM_KEY)
        optim = torch.optim.AdamW(policy.parameters(), lr=1.5e-4, betas=(0.9, 0.99), fused=fused_optimizer(device))
        return policy, loss, optim

    rows = [_step_row(f"stage 2 {p}", build, batch, device, sizes, peak, precision=p, compile=False, tmp=tmp)
            for p in ("fp32", "bf16")]
    return {"preset": sizes["preset"], "rows": rows}


def inference(device: torch.device, opts: argparse.Namespace) -> dict[str, Any]:
    """Batch-1 latency of the flow sampling (10 Euler steps) and of the decode of 8 actions."""
    sizes = _sizes(opts)
    torch.manual_seed(0)
    policy, edar = _policy(sizes["preset"]).to(device).eval(), _edar(sizes["preset"]).to(device).eval()
    n, d = CONTEXT
    ctx = torch.randn(1, n, d, device=device)
    state, instr = torch.randn(1, STATE_DIM, device=device), torch.randn(1, INSTRUCTION_DIM, device=device)
    z = torch.randn(1, NUM_LATENT, LATENT_DIM, device=device)
    rows = []
    for precision in ("fp32", "bf16"):
        policy.precision = precision

        def sample() -> torch.Tensor:
            with torch.inference_mode():
                return policy.sample(ctx, state, instr, deterministic=True)

        def decode(precision: str = precision) -> torch.Tensor:
            with torch.inference_mode(), autocast(precision, device=device):
                return edar.decode_actions(z, None, num_actions=8)

        for name, fn in (("flow sampling (10 steps)", sample), ("decode 8 actions", decode)):
            times = _timed(fn, device, calls=sizes["calls"], warmup=sizes["warmup"] + 2)
            rows.append({"name": f"{name} {precision}", "precision": precision, "ms_median": 1e3 * statistics.median(times),
                         "ms_p90": 1e3 * sorted(times)[int(0.9 * (len(times) - 1))], "calls": len(times)})
    return {"preset": sizes["preset"], "rows": rows}


def pipeline(device: torch.device, opts: argparse.Namespace, tmp: Path) -> dict[str, Any]:
    """Both stages through the library's entry points with ``device=``, then the agent loaded there."""
    from edar_rl.agent import Agent
    from edar_rl.context import ContextSpec
    from edar_rl.data.synthetic import write_synthetic_dataset
    from edar_rl.data.training_batches import context_shape, make_chunk_dataset
    from edar_rl.modules import EDAR, EDARConfig
    from edar_rl.trainer import seed_everything, train_edar, train_policy

    preset = "cpu_tiny" if opts.toy else "cpu_small"
    steps = 4 if opts.toy else 20
    data = write_synthetic_dataset(tmp / "data", episode_lengths=(40, 30, 50), with_images=False, overwrite=True)
    seed_everything(0)
    spec = ContextSpec(kind="sim_state")
    ds = make_chunk_dataset(data, spec, chunk_size=16, seed=0, progress=False, device=device)
    n, d = context_shape(ds, spec)
    edar = EDAR(EDARConfig.from_preset(preset, action_dim=4, chunk_size=16, context_dim=d, num_context_tokens=n))
    t0 = time.perf_counter()
    e = train_edar(edar, ds, context=spec, out_dir=tmp / "edar", steps=steps, batch_size=16, progress=False,
                   device=device, log_every=steps)
    t1 = time.perf_counter()
    p = train_policy(ds, context=spec, out_dir=tmp / "policy", edar=edar, preset=preset, steps=steps, batch_size=16,
                     stats_samples=64, progress=False, device=device, log_every=steps)
    t2 = time.perf_counter()
    agent = Agent.from_pretrained(p["agent_dir"], device=device)
    off = [name for module in (agent.policy, agent.edar) for name, t in
           [*module.named_parameters(), *module.named_buffers()] if t.device != device]
    if off:
        raise AssertionError(f"not on {device} after from_pretrained: {off[:5]}")
    return {"agent_dir": p["agent_dir"], "preset": preset, "steps": steps, "train_edar_s": t1 - t0,
            "train_policy_s": t2 - t1, "stage1_loss": e["train/loss"], "stage2_loss": p["train/loss"]}


def evaluation(device: torch.device, opts: argparse.Namespace, agent_dir: str | None, tmp: Path) -> dict[str, Any]:
    """Meta-World episodes of the pipeline's agent with its policy on ``device``."""
    import importlib.util

    if importlib.util.find_spec("metaworld") is None:
        raise Skipped('Meta-World is not installed: pip install -e ".[metaworld]"')
    if agent_dir is None:
        raise RuntimeError("no agent: the pipeline section failed")
    from edar_rl.agent import AgentEnvFactory, AgentPolicyFactory
    from edar_rl.eval.metaworld import evaluate_metaworld

    episodes, horizon = (2, 24) if opts.toy else (10, 500)
    workers = 0 if opts.toy else opts.eval_workers
    t0 = time.perf_counter()
    summary = evaluate_metaworld(
        AgentEnvFactory(agent_dir, max_episode_steps=horizon, device=str(device)),
        policy_factory=AgentPolicyFactory(agent_dir, device=str(device)), tasks=["reach-v3"],
        episodes_per_task=episodes, seed=1000, max_steps=horizon // 8 + 1, num_workers=workers,
        out_dir=tmp / "eval", progress=False)
    wall = time.perf_counter() - t0
    records = summary["episodes"]
    policy_steps = sum(r["length"] for r in records)
    return {"episodes": len(records), "workers": workers, "wall_s": wall, "episodes_per_s": len(records) / wall,
            "policy_steps_per_s": policy_steps / wall, "env_steps": sum(r["env_steps"] for r in records),
            "success_rate_untrained": summary["task_mean"]}


def run_checks(opts: argparse.Namespace) -> dict[str, Any]:
    """Every section in turn; a failed one is recorded with its traceback and the next ones still run."""
    results: dict[str, Any] = {"argv": sys.argv[1:], "toy": bool(opts.toy), "sections": {}}
    try:
        device = prepare_device(resolve_device(opts.device))
    except Exception as err:  # noqa: BLE001 - reported like any other failure
        results["sections"]["environment"] = {"status": "failed", "error": f"{type(err).__name__}: {err}"}
        return results
    peak: float | None = None
    agent_dir: str | None = None
    with tempfile.TemporaryDirectory(prefix="edar_gpu_check_") as scratch:
        tmp = Path(scratch)
        for name in SECTIONS:
            t0 = time.perf_counter()
            try:
                if opts.inject_failure == name:
                    raise InjectedFailure(f"--inject-failure {name}")
                if name == "environment":
                    out = environment(device, opts)
                    peak = out["bf16_peak_tflops"]
                elif name == "stage1":
                    out = stage1(device, opts, peak, tmp)
                elif name == "stage2":
                    out = stage2(device, opts, peak, tmp)
                elif name == "inference":
                    out = inference(device, opts)
                elif name == "pipeline":
                    out = pipeline(device, opts, tmp)
                    agent_dir = out["agent_dir"]
                else:
                    out = evaluation(device, opts, agent_dir, tmp)
                record = {"status": "ok", **out}
            except Skipped as why:
                record = {"status": "skipped", "reason": str(why)}
            except Exception as err:  # noqa: BLE001 - every failure is reported, the other sections still run
                record = {"status": "failed", "error": f"{type(err).__name__}: {err}", "traceback": traceback.format_exc()}
            record["seconds"] = time.perf_counter() - t0
            results["sections"][name] = record
            print(f"[gpu_check] {name}: {record['status']} ({record['seconds']:.1f} s)"
                  + (f" {record.get('error') or record.get('reason')}" if record["status"] != "ok" else ""), flush=True)
    results["device"] = str(device)
    results["failed"] = sorted(k for k, v in results["sections"].items() if v["status"] == "failed")
    return results


def _f(value: Any, fmt: str) -> str:
    return "–" if value is None else format(value, fmt)


def markdown(results: dict[str, Any]) -> str:
    """The results as a Markdown report: the environment, one table of steps and latencies, the checks."""
    sec = results["sections"]
    env = sec.get("environment", {})
    gpu = env.get("gpu") or {}
    title = gpu.get("name") or results.get("device", "?")
    lines = [f"# gpu_check: {title}{' (toy sizes)' if results['toy'] else ''}", ""]
    if env.get("status") == "ok":
        smi = env.get("nvidia_smi") or {}
        lines += [f"device {env['device']}, torch {env['torch']}, CUDA build {env['cuda_build']}, cuDNN {env['cudnn']}, "
                  f"driver {smi.get('driver', '–')}, Python {env['python']}; "
                  + (f"{gpu['memory_gib']} GiB, compute capability {gpu['capability']}, " if gpu else "")
                  + f"bf16 peak {_f(env['bf16_peak_tflops'], '.0f')} TFLOP/s; edar_rl {env['edar_rl_git'][:10]}", ""]
    lines += ["| step | precision | batch | ms/step | samples/s | GFLOP/step | TFLOP/s | MFU (bf16 peak) |",
              "|---|---|---:|---:|---:|---:|---:|---:|"]
    for name in ("stage1", "stage2"):
        for r in sec.get(name, {}).get("rows", []):
            lines.append(f"| {r['name']} ({sec[name]['preset']}, {r['parameters'] / 1e6:.1f} M params) | {r['precision']} "
                         f"| {r['batch']} | {r['ms_per_step']:.2f} | {r['samples_per_s']:.0f} | {r['gflop_per_step']:.1f} "
                         f"| {r['tflops']:.2f} | {_f(r['mfu'] and 100 * r['mfu'], '.1f')}{'%' if r['mfu'] else ''} |")
    rows = sec.get("inference", {}).get("rows", [])
    if rows:
        lines += ["", "| batch-1 inference | ms (median) | ms (p90) |", "|---|---:|---:|"]
        lines += [f"| {r['name']} ({sec['inference']['preset']}) | {r['ms_median']:.3f} | {r['ms_p90']:.3f} |"
                  for r in rows]
    lines += ["", "| check | status | seconds | result |", "|---|---|---:|---|"]
    for name, r in sec.items():
        if r["status"] != "ok":
            what = r.get("error") or r.get("reason", "")
        elif name == "pipeline":
            what = (f"train_edar {r['train_edar_s']:.1f} s, train_policy {r['train_policy_s']:.1f} s ({r['steps']} steps "
                    f"each, {r['preset']}); agent loaded on the device")
        elif name == "evaluation":
            what = (f"{r['episodes']} episodes in {r['wall_s']:.1f} s ({r['episodes_per_s']:.2f}/s, "
                    f"{r['policy_steps_per_s']:.1f} policy steps/s, {r['workers']} workers); untrained agent")
        else:
            what = ""
        lines.append(f"| {name} | {r['status']} | {r['seconds']:.1f} | {what} |")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="auto", help="auto (default), cpu, cuda or cuda:N")
    parser.add_argument("--toy", action="store_true", help="toy sizes (CI on the CPU): nothing is measured")
    parser.add_argument("--compile", action="store_true", help="also time the compiled bf16 stage-1 step")
    parser.add_argument("--batch-size", type=int, default=64, help="training batch (the paper's: 64)")
    parser.add_argument("--steps", type=int, default=30, help="timed training steps per row")
    parser.add_argument("--eval-workers", type=int, default=2, help="evaluation worker processes (sharing the GPU)")
    parser.add_argument("--peak-tflops", type=float, default=None, help="the card's dense bf16 peak, for the MFU")
    parser.add_argument("--out", type=Path, default=None, help="folder of results.json / results.md")
    parser.add_argument("--inject-failure", choices=SECTIONS, default=None, help=argparse.SUPPRESS)
    opts = parser.parse_args(argv)
    results = run_checks(opts)
    env = results["sections"].get("environment", {})
    label = ((env.get("gpu") or {}).get("name") or results.get("device") or "unknown") + ("_toy" if opts.toy else "")
    out = opts.out or ROOT / "benchmarks" / "results" / "gpu_check" / re.sub(r"[^A-Za-z0-9.]+", "_", label).strip("_")
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(results, indent=2, default=str) + "\n")
    (out / "results.md").write_text(markdown(results))
    print(markdown(results))
    print(f"[gpu_check] wrote {out / 'results.json'} and {out / 'results.md'}")
    return 1 if results.get("failed") or "device" not in results else 0


if __name__ == "__main__":
    sys.exit(main())
