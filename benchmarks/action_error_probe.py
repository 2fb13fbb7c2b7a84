"""Offline action-error probe of a comparison run: where, per task, does each variant lose precision?

For every finished cell of a ``compare_metaworld.py`` output folder, on the same sample of
demonstration chunks (from the run's own dataset, seeded):

* **stage 1, reconstruction** (latent variants): ``decode(encode(A_t, X_t))`` against ``A_t``;
* **stage 2, prediction**: the policy's deterministic sample (``Z_0 = 0``, what evaluation runs),
  decoded by the variant's frozen decoder (latent variants) or taken as the chunk (raw chunks;
  the MLP peer's regressed chunk), against the demonstrated chunk.

Errors are the mean squared error in normalised action units over the first ``n_exec`` (executed)
steps, per task. With ``--state-noise`` / ``--token-noise`` the stage-2 prediction is repeated with
Gaussian noise of ``sigma`` times each dimension's spread over the sample added to the policy's
normalised proprio state / to the context tokens (the same draw for every cell): how far the chunk
moves when the observation is a little off the demonstrations, as it is in closed loop. With
``--episode-step N`` the sample is instead the chunk at step ``N`` of every demonstration (``0``: each
episode's first chunk; where the robot starts every episode in the same pose, as in Meta-World, those
chunks differ only by the scene, so their error says how precisely a variant reads it). Success
rates say *that* a variant fails a task; this says whether the decoder (stage 1) or the latent
policy (stage 2) is where the chunk goes wrong. It is an open-loop figure:
a small error near a goal can still fail a closed-loop episode.

Command::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/action_error_probe.py \\
        --compare-dir benchmarks/results/compare/sim_state --out benchmarks/results/probe/sim_state
        # + --state-noise 0.1 0.2 0.4 --token-noise 0.1 0.2 0.4: the perturbed-condition errors

Writes ``probe.json`` and ``probe.md`` in ``--out``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.compare_metaworld import VARIANTS, MLPAgent, _task_order  # noqa: E402
from edar_rl import keys as K  # noqa: E402

__all__ = ["probe_cell", "main"]


def _per_task(err: torch.Tensor, task: torch.Tensor, names: Sequence[str]) -> dict[str, float]:
    return {n: float(err[task == i].mean()) for i, n in enumerate(names) if bool((task == i).any())}


def perturbations(batch, state_noise: Sequence[float], token_noise: Sequence[float],
                  seed: int) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """``{"state@s" | "tokens@s": (context, state)}``: the batch's conditions with ``N(0, (s * spread)^2)`` added
    to one of them, ``spread`` being each dimension's standard deviation over the batch."""
    context, state = batch.get(K.VISUAL_TOKENS_KEY), batch.get(K.STATE_NORM_KEY)
    out = {}
    for what, sigmas, x in (("state", state_noise, state), ("tokens", token_noise, context)):
        # one draw per condition, scaled per sigma: the sigma columns are one curve
        unit = x.std(0, keepdim=True) * torch.randn(x.shape, generator=torch.Generator().manual_seed(seed + 1))
        for s in sigmas:
            moved = x + float(s) * unit
            out[f"{what}@{s:g}"] = (moved, state) if what == "tokens" else (context, moved)
    return out


@torch.no_grad()
def probe_cell(cell: Path, batch, names: Sequence[str], instructions: torch.Tensor,
               perturbed: dict[str, tuple[torch.Tensor, torch.Tensor]] | None = None) -> dict[str, Any]:
    """Stage-1 and stage-2 errors of one ``cells/<variant>/seed<k>`` folder on ``batch`` (and, per entry of
    ``perturbed``, the stage-2 error on those conditions: :func:`perturbations`)."""
    from edar_rl.agent import load_agent_cached

    mlp = cell.parent.name == "mlp"
    agent = load_agent_cached(str(cell / "policy" / "agent"), MLPAgent if mlp else None)
    n_exec = agent.n_exec
    actions, context = batch.get(K.ACTION_CHUNK_KEY), batch.get(K.VISUAL_TOKENS_KEY)
    task = batch.get(K.TASK_KEY).long().reshape(-1)
    out: dict[str, Any] = {}
    if agent.edar is not None:
        edar = agent.edar.eval()
        z = edar.encode(actions, context if edar.config.encoder_context else None)
        recon = ((edar.decode_actions(z, context) - actions) ** 2).mean(-1)[:, :n_exec]
        out["reconstruction"] = {"all": float(recon.mean()), "per_task": _per_task(recon, task, names)}

    def predicted(ctx: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        if mlp:  # the peer regresses the normalised chunk directly
            return agent.policy(ctx, state, instructions[task])
        pred = agent.policy.sample(ctx, state, instructions[task], deterministic=True)
        return pred if agent.edar is None else agent.edar.decode_actions(pred, ctx)

    err = ((predicted(context, batch.get(K.STATE_NORM_KEY)) - actions) ** 2).mean(-1)[:, :n_exec]
    out["prediction"] = {"all": float(err.mean()), "per_task": _per_task(err, task, names)}
    if perturbed:
        out["perturbed"] = {name: float(((predicted(ctx, state) - actions) ** 2).mean(-1)[:, :n_exec].mean())
                            for name, (ctx, state) in perturbed.items()}
    return out


def _mean(values: list[float]) -> float:
    return sum(values) / len(values)


def _markdown(res: dict[str, Any]) -> str:
    tasks = res["tasks"]
    lines = ["# Offline action-error probe", "",
             f"{res['date']}; comparison folder `{res['compare_dir']}`; {res['num_chunks']} demonstration chunks "
             + (f"(sampling seed {res['seed']})" if res.get("episode_step") is None
                else f"(the chunk at step {res['episode_step']} of every demonstration)")
             + "; MSE in normalised action units over the executed steps, mean over "
             f"the seeds {res['seeds']}. Command: `{res['command']}`.", ""]
    for stage, title in (("prediction", "Stage 2: policy prediction, decoded"),
                         ("reconstruction", "Stage 1: reconstruction through the frozen EDAR")):
        if not any(stage in c for per_seed in res["cells"].values() for c in per_seed.values()):
            continue  # no latent variant: no stage-1 table
        lines += [f"## {title}", "", "| variant | all | " + " | ".join(tasks) + " |",
                  "|---|---:|" + "---:|" * len(tasks)]
        for variant, per_seed in res["cells"].items():
            rows = [c[stage] for c in per_seed.values() if stage in c]
            if not rows:
                continue
            cols = [_mean([r["per_task"][t] for r in rows if t in r["per_task"]]) for t in tasks]
            lines.append(f"| {VARIANTS[variant].label if variant in VARIANTS else variant} | "
                         f"{_mean([r['all'] for r in rows]):.4f} | " + " | ".join(f"{c:.4f}" for c in cols) + " |")
        lines.append("")
    names = list(res.get("perturbed", []))
    if names:
        lines += ["## Stage 2 with perturbed conditions (all tasks)", "",
                  "Noise of sigma x each dimension's spread over the sample, on the normalised proprio state "
                  "(`state@sigma`) or on the context tokens (`tokens@sigma`).", "",
                  "| variant | clean | " + " | ".join(names) + " |", "|---|---:|" + "---:|" * len(names)]
        for variant, per_seed in res["cells"].items():
            rows = list(per_seed.values())
            lines.append(f"| {VARIANTS[variant].label if variant in VARIANTS else variant} | "
                         f"{_mean([r['prediction']['all'] for r in rows]):.4f} | "
                         + " | ".join(f"{_mean([r['perturbed'][n] for r in rows]):.4f}" for n in names) + " |")
        lines.append("")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    from edar_rl.agent import load_agent_cached
    from edar_rl.context import ContextSpec, prepare_context
    from edar_rl.data.training_batches import make_chunk_dataset, sample_batch
    from edar_rl.policies.instruction import make_instruction_encoder

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--compare-dir", required=True)
    p.add_argument("--num-chunks", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--state-noise", type=float, nargs="*", default=[],
                   help="sigmas of noise on the policy's normalised proprio state (x each dimension's spread)")
    p.add_argument("--token-noise", type=float, nargs="*", default=[],
                   help="sigmas of noise on the context tokens (x each dimension's spread)")
    p.add_argument("--episode-step", type=int, default=None,
                   help="probe the chunk at this step of every demonstration (0: the first chunks) instead of "
                        "--num-chunks random ones")
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    root = Path(args.compare_dir)
    cells = sorted(root.glob("cells/*/seed*/cell.json"))
    if not cells:
        raise FileNotFoundError(f"no finished cell (cells/<variant>/seed<k>/cell.json) under {root}")
    config = json.loads((root / "results.json").read_text())["config"] if (root / "results.json").exists() else {}
    first_cell = cells[0].parent  # the spec, chunk size and instruction set every cell shares
    first = load_agent_cached(str(first_cell / "policy" / "agent"),
                              MLPAgent if first_cell.parent.name == "mlp" else None)
    spec: ContextSpec = first.context
    ds = make_chunk_dataset(config.get("data_dir", root / "data"), spec, chunk_size=first.chunk_size, seed=args.seed,
                            progress=False)
    if args.episode_step is None:
        batch = sample_batch(ds, spec, args.num_chunks, torch.Generator().manual_seed(args.seed))
    else:
        starts = ds.starts_at_step(args.episode_step)
        if not starts.numel():
            raise ValueError(f"--episode-step {args.episode_step}: no demonstration of {root} is that long")
        batch = prepare_context(ds.chunks_at(starts), spec)
    names = list(ds.tasks)
    instructions = make_instruction_encoder(**first.instruction).encode(list(ds.instructions)).float()
    res: dict[str, Any] = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "compare_dir": str(root),
                           "num_chunks": int(batch.shape[0]), "seed": args.seed, "episode_step": args.episode_step,
                           "command": "python benchmarks/action_error_probe.py "
                                      + " ".join(argv if argv is not None else sys.argv[1:]),
                           "tasks": sorted(names, key=_task_order), "cells": {}}
    perturbed = perturbations(batch, args.state_noise, args.token_noise, args.seed)
    if perturbed:
        res["perturbed"] = list(perturbed)
    order = {v: i for i, v in enumerate(VARIANTS)}
    for path in sorted(cells, key=lambda c: (order.get(c.parent.parent.name, 99), c.parent.name)):
        variant, seed = path.parent.parent.name, path.parent.name
        res["cells"].setdefault(variant, {})[seed] = probe_cell(path.parent, batch, names, instructions, perturbed)
    res["seeds"] = sorted({s for per_seed in res["cells"].values() for s in per_seed})
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "probe.json").write_text(json.dumps(res, indent=1))
    (out / "probe.md").write_text(_markdown(res))
    print(_markdown(res))
    return res


if __name__ == "__main__":
    main()
