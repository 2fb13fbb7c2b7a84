"""Why EDAR's latents cost success: measurements on a comparison run's cells (issue 20).

On one training seed of a ``compare_metaworld.py`` output folder (its ``raw_chunk``,
``action_only`` and ``edar`` cells; any other latent row present is measured too), on the same
sample of unpadded demonstration chunks (the run's own dataset, seeded):

1. **Latent statistics** (``latent_stats``): the stage-2 target as the flow sees it, i.e. after the
   policy's stored normalisation (``target_loc`` / ``target_scale``): the standard deviation and
   mean of every (token, dim) coordinate (1 and 0 when the normalisation fits), the share of the
   pooled variance that is between-token offsets, and the spectrum of the flattened target
   (condition number, participation ratio).
2. **Decoder gain** (``decoder_gain``): action change per unit of target error, the Jacobian of the
   executed chunk (normalised action units) with respect to the normalised target,
   ``||J||_F^2 / (n_exec A)``: the action MSE an isotropic target error of unit variance per
   coordinate causes (raw chunks: the mean squared action scale). Also along the target's
   principal directions, against the data's variance there.
3. **Context sensitivity** (``context_sensitivity``): does decoding the actions read ``X_t`` (the
   demonstration's own latent decoded with a shuffled or perturbed context), and how much the
   *target* latent moves, and its decoded chunk, when the encoder sees the context of a nearby
   frame of the same demonstration or a noisy one (Gaussian noise of the given std, in normalised
   state units, on every entry that varies in the data): what a policy drifting off the
   demonstrations must reproduce.
4. **Sampling** (``sampling``): the policy's open-loop prediction, in target units and decoded,
   with ``Z_0 = 0`` (evaluation's deterministic sample) and ``Z_0 ~ N(0, I)``, for several Euler
   step counts.
5. **Closed loop** (``closed_loop``, ``--closed-loop-tasks``): deterministic episodes of each row;
   at every chunk boundary the scripted expert is rolled out from a snapshot of the simulator to
   give the chunk it would have executed from the visited state; *every* row's prediction at that
   state is compared to it (action MSE in normalised units over the executed steps), and every
   latent row's autoencoder reconstructs it there (is the visited state off the encoder's data?),
   split into the approach (first 4 chunks) and what follows.

Command (one seed of a comparison folder; ~2-5 min on one core, the closed loop most of it)::

    OMP_NUM_THREADS=1 MUJOCO_GL=egl .venv/bin/python benchmarks/latent_rootcause.py \\
        --compare-dir benchmarks/results/compare/sim_state --seed 0 --closed-loop-tasks reach-v3 \\
        --out benchmarks/results/rootcause/sim_state

Writes ``rootcause.json`` and ``rootcause.md`` in ``--out``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from edar_rl import keys as K  # noqa: E402

__all__ = ["latent_stats", "decoder_gain", "context_sensitivity", "sampling", "per_task", "closed_loop", "main"]

_ROWS = ("raw_chunk", "action_only", "edar", "no_context", "no_future", "single_decoder", "two_decoders")


# ----------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------
def _target(agent, actions: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
    """The stage-2 target in data units: EDAR latents, or the normalised chunk (raw chunks)."""
    if agent.edar is None:
        return actions
    return agent.edar.encode(actions, context if agent.edar.config.encoder_context else None)


def _decode(agent, target: torch.Tensor, context: torch.Tensor | None = None) -> torch.Tensor:
    """Target (data units) -> normalised chunk ``(B, H, A)``."""
    return target if agent.edar is None else agent.edar.decode_actions(target, context)


def _exec_mse(chunk: torch.Tensor, ref: torch.Tensor, n_exec: int) -> torch.Tensor:
    """Per-sample MSE over the executed steps, ``(B,)``."""
    return ((chunk[:, :n_exec] - ref[:, :n_exec]) ** 2).mean((-1, -2))


def _spectrum(flat: torch.Tensor) -> dict[str, Any]:
    cov = torch.cov(flat.T.double())
    eig = torch.linalg.eigvalsh(cov).clamp_min(0).flip(0)  # descending
    total = float(eig.sum())
    cum = torch.cumsum(eig, 0) / total
    return {
        "eigenvalues": [float(e) for e in eig],
        "condition_number": float(eig[0] / eig[-1].clamp_min(1e-12)),
        "participation_ratio": float(total**2 / (eig**2).sum()),
        "dims_for_99pct": int((cum < 0.99).sum()) + 1,
        "total_variance": total,
    }


# ----------------------------------------------------------------------------------------------
# 1. latent statistics
# ----------------------------------------------------------------------------------------------
@torch.no_grad()
def latent_stats(agent, batch) -> dict[str, Any]:
    """How the policy's normalisation leaves the target: per-coordinate std/mean, token offsets, spectrum."""
    actions, context = batch.get(K.ACTION_CHUNK_KEY), batch.get(K.VISUAL_TOKENS_KEY)
    z = _target(agent, actions, context).float()  # (M, T, d)
    zn = agent.policy.normalize_target(z)
    std = zn.std(0, correction=0)  # (T, d)
    mean = zn.mean(0)
    # pooled variance per dim = within-token variance + variance of the token means
    pooled = z.var((0, 1), correction=0)  # (d,)
    between = z.mean(0).var(0, correction=0)  # (d,)
    per_token_std = z.std(0, correction=0)  # (T, d), data units
    return {
        "shape": list(z.shape[1:]),
        "raw_std_per_coordinate": per_token_std.tolist(),
        "raw_mean_per_coordinate": z.mean(0).tolist(),
        "normalised_std": {"min": float(std.min()), "median": float(std.median()), "max": float(std.max()),
                           "per_coordinate": std.tolist()},
        "normalised_abs_mean": {"median": float(mean.abs().median()), "max": float(mean.abs().max())},
        "between_token_share": [float(b / p) for b, p in zip(between, pooled)],
        "spectrum": _spectrum(zn.flatten(1)),
        "target_scale": agent.policy.target_scale[0].tolist(),
    }


# ----------------------------------------------------------------------------------------------
# 2. decoder gain
# ----------------------------------------------------------------------------------------------
def decoder_gain(agent, batch, *, num: int = 128) -> dict[str, Any]:
    """``||d a_exec / d z_norm||_F^2 / (n_exec A)``, overall and along the target's principal directions."""
    from torch.func import jacrev, vmap

    actions, context = batch.get(K.ACTION_CHUNK_KEY)[:num], batch.get(K.VISUAL_TOKENS_KEY)[:num]
    n_exec = agent.n_exec
    policy = agent.policy
    with torch.no_grad():
        zn = policy.normalize_target(_target(agent, actions, context).float())  # (B, T, d)
        all_zn = policy.normalize_target(_target(agent, batch.get(K.ACTION_CHUNK_KEY),
                                                 batch.get(K.VISUAL_TOKENS_KEY)).float()).flatten(1)

    def f(one: torch.Tensor) -> torch.Tensor:
        chunk = _decode(agent, policy.denormalize_target(one[None]))[0]  # (H, A)
        return chunk[:n_exec].reshape(-1)

    with warnings.catch_warnings():  # vmap has no batching rule for CPU flash attention: a slower loop, same values
        warnings.filterwarnings("ignore", message="There is a performance drop")
        jac = vmap(jacrev(f))(zn).detach().flatten(2)  # (B, n_exec*A, T*d)
    out_dim = jac.shape[1]
    frob = jac.pow(2).sum((1, 2)) / out_dim  # (B,)
    # principal directions of the normalised target (over the whole sample)
    cov = torch.cov(all_zn.T.double()).float()
    eig, vec = torch.linalg.eigh(cov)
    eig, vec = eig.flip(0), vec.flip(1)  # descending
    along = (jac @ vec).pow(2).sum(1).mean(0) / out_dim  # (T*d,): gain along each direction
    # gain weighted by the data's own variance: the action variance the data spends per direction
    return {
        "gain": float(frob.mean()),
        "gain_along_pcs": [float(g) for g in along],
        "pc_variance": [float(e) for e in eig],
        "gain_top_half": float(along[: len(along) // 2].mean()),
        "gain_bottom_half": float(along[len(along) // 2 :].mean()),
    }


# ----------------------------------------------------------------------------------------------
# 3. context sensitivity
# ----------------------------------------------------------------------------------------------
@torch.no_grad()
def context_sensitivity(agent, batch, frames, spec, *, offsets: Sequence[int] = (2, 4, 8),
                        noise: Sequence[float] = (0.05, 0.1, 0.3)) -> dict[str, Any] | None:
    """Does decoding read ``X_t``; how the target latent and its decoded chunk move with the context."""
    if agent.edar is None:
        return None
    from tensordict import TensorDict

    edar = agent.edar
    actions, context = batch.get(K.ACTION_CHUNK_KEY), batch.get(K.VISUAL_TOKENS_KEY)
    n_exec = agent.n_exec
    z = edar.encode(actions, context if edar.config.encoder_context else None)
    zn = agent.policy.normalize_target(z)
    recon = _exec_mse(edar.decode_actions(z, context), actions, n_exec)
    out: dict[str, Any] = {"reconstruction": float(recon.mean())}
    # decoding with the wrong scene: a shuffled context through the full decoder (visual tokens present)
    shuffled = context[torch.randperm(len(context), generator=torch.Generator().manual_seed(0))]
    full = edar.decode(z, context if edar.decoder.visual_from_context else None)[0]
    full_shuf = edar.decode(z, shuffled if edar.decoder.visual_from_context else None)[0]
    out["decode_reads_context"] = bool(edar.decode_actions_needs_context)
    out["decode_shuffled_context_max_abs_change"] = float((full - full_shuf).abs().max())
    if not edar.config.encoder_context:
        out["encoder_reads_context"] = False
        return out
    out["encoder_reads_context"] = True
    tok = spec.batch_state_tokens
    rows = batch.get(K.INDEX_KEY).long().reshape(-1)
    episode = frames.get(K.EPISODE_KEY).reshape(-1)
    sim_all = frames.get(K.SIM_STATE_KEY)
    stats = agent.normalization

    def tokens(flat_norm: torch.Tensor) -> torch.Tensor:
        return tok(TensorDict({"s": flat_norm}, batch_size=flat_norm.shape[:-1])).get(K.VISUAL_TOKENS_KEY)

    def moved(ctx2: torch.Tensor, keep: torch.Tensor) -> dict[str, float]:
        z2 = edar.encode(actions[keep], ctx2)
        zn2 = agent.policy.normalize_target(z2)
        chunk2 = edar.decode_actions(z2, ctx2)
        return {
            "latent_shift_rms": float((zn2 - zn[keep]).pow(2).mean().sqrt()),
            "latent_rms": float(zn[keep].pow(2).mean().sqrt()),
            "decoded_change_mse": float(_exec_mse(chunk2, edar.decode_actions(z[keep], None
                                                  if not edar.decode_actions_needs_context else context[keep]),
                                                  n_exec).mean()),
            "decoded_vs_demo_mse": float(_exec_mse(chunk2, actions[keep], n_exec).mean()),
            "n": int(keep.sum()),
        }

    out["nearby_frame"] = {}
    for k in offsets:
        target = (rows + k).clamp_max(len(episode) - 1)
        keep = episode[target] == episode[rows]
        flat = stats.normalize("sim_state", sim_all[target[keep]].float())
        out["nearby_frame"][str(k)] = moved(tokens(flat), keep)
    out["noise"] = {}
    gen = torch.Generator().manual_seed(1)
    flat0 = batch.get(K.SIM_STATE_NORM_KEY).float()  # the normalised state the tokens are cut from
    keep = torch.ones(len(flat0), dtype=torch.bool)
    varying = (flat0.std(0) > 1e-6).to(flat0.dtype)  # constant entries (empty object slots) stay as in the data
    for sigma in noise:
        out["noise"][str(sigma)] = moved(tokens(flat0 + sigma * varying * torch.randn(flat0.shape, generator=gen)),
                                         keep)
    return out


# ----------------------------------------------------------------------------------------------
# 4. sampling: Z_0 and Euler steps
# ----------------------------------------------------------------------------------------------
@torch.no_grad()
def sampling(agent, batch, instructions, *, steps: Sequence[int] = (1, 2, 5, 10, 20, 50), draws: int = 4,
             task_names: Sequence[str] = ()) -> dict[str, Any]:
    """Open-loop prediction error (normalised target and decoded) per Euler step count and ``Z_0``."""
    actions, context = batch.get(K.ACTION_CHUNK_KEY), batch.get(K.VISUAL_TOKENS_KEY)
    state = batch.get(K.STATE_NORM_KEY)
    task = batch.get(K.TASK_KEY).long().reshape(-1)
    instr = instructions[task]
    policy, n_exec = agent.policy, agent.n_exec
    zn_true = policy.normalize_target(_target(agent, actions, context).float())
    out: dict[str, Any] = {}
    gen = torch.Generator().manual_seed(2)
    for s in steps:
        row: dict[str, Any] = {}
        for mode in ("zero", "random"):
            n = 1 if mode == "zero" else draws
            lat, act = [], []
            for _ in range(n):
                z0 = torch.zeros_like(zn_true) if mode == "zero" else torch.randn(zn_true.shape, generator=gen)
                pred = policy.sample(context, state, instr, z0=z0, steps=s)
                lat.append((policy.normalize_target(pred) - zn_true).pow(2).mean((-1, -2)))
                act.append(_exec_mse(_decode(agent, pred, context), actions, n_exec))
            lat_t, act_t = torch.stack(lat).mean(0), torch.stack(act).mean(0)
            row[mode] = {"target_mse": float(lat_t.mean()), "action_mse": float(act_t.mean()),
                         "action_mse_per_task": {task_names[i]: float(act_t[task == i].mean())
                                                 for i in range(len(task_names)) if bool((task == i).any())}}
        out[str(s)] = row
    return out


# ----------------------------------------------------------------------------------------------
# 4b. per task: reconstruction floor, stage-2 difficulty, decoder gain, beside closed-loop success
# ----------------------------------------------------------------------------------------------
#: Flow times at which the per-task stage-2 loss is read (a fixed grid, so rows share one estimate).
FLOW_TIMES: tuple[float, ...] = tuple((i + 0.5) / 10 for i in range(10))


@torch.no_grad()
def _flow_loss_per_sample(agent, zn_true: torch.Tensor, context, state, instr, *, seed: int) -> torch.Tensor:
    """The stage-2 objective per sample, ``(B,)``: velocity MSE in normalised target units, averaged over
    :data:`FLOW_TIMES` with one fixed noise draw per time (the training loss without its random time)."""
    from edar_rl.policies.flow_matching import interpolate, target_velocity

    policy = agent.policy
    gen = torch.Generator().manual_seed(seed)
    total = torch.zeros(len(zn_true))
    for t in FLOW_TIMES:
        z0 = torch.randn(zn_true.shape, generator=gen)
        tau = torch.full((len(zn_true),), t)
        v = policy.velocity(interpolate(z0, zn_true, tau), tau, context=context, state=state, instruction=instr)
        total += (v - target_velocity(z0, zn_true)).pow(2).mean((-1, -2))
    return total / len(FLOW_TIMES)


def per_task(agent, batch, instructions, task_names: Sequence[str], *, success: dict[str, float] | None = None,
             gain_per_task: int = 24, seed: int = 0) -> dict[str, Any]:
    """Per task, on the same demonstration chunks: what each interface costs and where.

    - ``reconstruction``: the autoencoder's action MSE (normalised units, executed steps) on the
      demonstration's own chunk -- the floor under any stage-2 policy of that row (0 for raw chunks);
    - ``flow_loss``: the stage-2 objective in the policy's normalised target units (how hard the
      target is to predict from the observation, every row normalised the same way);
    - ``open_loop``: the deterministic sample (``Z_0 = 0``, the policy's steps), decoded, against the
      demonstration's chunk; ``open_loop - reconstruction`` is what the prediction adds to the floor;
    - ``decoder_gain``: action MSE per unit of isotropic normalised-target error, on ``gain_per_task``
      chunks of the task;
    - ``success``: the cell's closed-loop success on that task (its ``cell.json``), when given.
    """
    actions, context = batch.get(K.ACTION_CHUNK_KEY), batch.get(K.VISUAL_TOKENS_KEY)
    state = batch.get(K.STATE_NORM_KEY)
    task = batch.get(K.TASK_KEY).long().reshape(-1)
    instr = instructions[task]
    policy, n_exec = agent.policy, agent.n_exec
    with torch.no_grad():
        target = _target(agent, actions, context).float()
        zn_true = policy.normalize_target(target)
        recon = (_exec_mse(_decode(agent, target, context), actions, n_exec) if agent.edar is not None
                 else torch.zeros(len(actions)))
        flow = _flow_loss_per_sample(agent, zn_true, context, state, instr, seed=seed)
        pred = policy.sample(context, state, instr, z0=torch.zeros_like(zn_true))
        open_loop = _exec_mse(_decode(agent, pred, context), actions, n_exec)
        target_err = (policy.normalize_target(pred) - zn_true).pow(2).mean((-1, -2))
    out: dict[str, Any] = {}
    for i, name in enumerate(task_names):
        keep = task == i
        if not bool(keep.any()):
            continue
        sub = batch[keep]
        out[name] = {
            "n": int(keep.sum()),
            "reconstruction": float(recon[keep].mean()),
            "flow_loss": float(flow[keep].mean()),
            "flow_loss_std": float(flow[keep].std()) if int(keep.sum()) > 1 else 0.0,
            "target_mse": float(target_err[keep].mean()),
            "open_loop": float(open_loop[keep].mean()),
            "decoder_gain": decoder_gain(agent, sub, num=gain_per_task)["gain"],
            "success": None if success is None else success.get(name),
        }
    return out


# ----------------------------------------------------------------------------------------------
# 5. closed loop
# ----------------------------------------------------------------------------------------------
def _snapshot(env) -> dict[str, Any]:
    d = env.data
    return {"qpos": d.qpos.copy(), "qvel": d.qvel.copy(), "mocap_pos": d.mocap_pos.copy(),
            "mocap_quat": d.mocap_quat.copy(), "act": d.act.copy() if d.act is not None else None,
            "prev_obs": env._prev_obs.copy(), "path": env.curr_path_length, "time": d.time,
            "last_obs": None if env._last_stable_obs is None else env._last_stable_obs.copy()}


def _restore(env, snap: dict[str, Any]) -> None:
    import mujoco

    d = env.data
    d.qpos[:], d.qvel[:] = snap["qpos"], snap["qvel"]
    d.mocap_pos[:], d.mocap_quat[:] = snap["mocap_pos"], snap["mocap_quat"]
    if snap["act"] is not None:
        d.act[:] = snap["act"]
    d.time = snap["time"]
    mujoco.mj_forward(env.model, d)
    env._prev_obs = snap["prev_obs"].copy()
    env.curr_path_length = snap["path"]
    env._last_stable_obs = snap["last_obs"]


def _expert_chunk(sim_env, expert, obs: np.ndarray, horizon: int) -> np.ndarray:
    """The scripted expert's next ``horizon`` actions from the simulator's current state (state restored)."""
    snap = _snapshot(sim_env)
    acts, o = [], obs
    for _ in range(horizon):
        a = expert(o)
        acts.append(a)
        o, *_ = sim_env.step(a)
    _restore(sim_env, snap)
    return np.stack(acts)


@torch.no_grad()
def _panel_errors(panel: dict[str, Any], td, ref_n: torch.Tensor) -> dict[str, dict[str, float]]:
    """At one visited state: every panel row's deterministic prediction (and, for latent rows, its
    autoencoder's reconstruction of the expert chunk) against the expert chunk ``ref_n`` ``(1, H, A)``."""
    ctx = td.get(K.VISUAL_TOKENS_KEY)[None]
    state = td.get(K.STATE_NORM_KEY)[None]
    instr = td.get(K.INSTRUCTION_EMBEDDING_KEY)[None]
    out = {}
    for name, agent in panel.items():
        n_exec = agent.n_exec
        pred = agent.policy.sample(ctx, state, instr, deterministic=True)
        row = {"pred_mse": float(_exec_mse(_decode(agent, pred, ctx), ref_n, n_exec)[0])}
        if agent.edar is not None:
            z_ref = agent.edar.encode(ref_n, ctx if agent.edar.config.encoder_context else None)
            row["recon_mse"] = float(_exec_mse(agent.edar.decode_actions(z_ref, ctx), ref_n, n_exec)[0])
            row["latent_err"] = float((agent.policy.normalize_target(pred)
                                       - agent.policy.normalize_target(z_ref)).pow(2).mean())
        out[name] = row
    return out


@torch.no_grad()
def closed_loop(agent, task: str, *, episodes: int, panel: dict[str, Any] | None = None, seed: int = 1000,
                max_steps: int = 500) -> dict[str, Any]:
    """Deterministic episodes of ``agent`` on ``task``; at every chunk boundary the expert's chunk from the
    visited state, against which every row of ``panel`` (default: ``agent`` alone) is measured there."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from edar_rl.envs.libs.metaworld_experts import scripted_expert

    expert = scripted_expert(task)
    actor = agent.actor()
    panel = panel or {"self": agent}
    H, n_exec = agent.chunk_size, agent.n_exec
    norm = agent.normalization
    per_episode = []
    for i in range(episodes):
        env = agent.make_metaworld_env(task, episode_index=i, seed=seed + i, max_episode_steps=max_steps)
        env.set_seed(seed + i)
        torch.manual_seed(seed + i)
        sim_env = env.base_env._env
        sim_env.max_path_length = 10**9  # the expert's look-ahead may pass step 500; the wrapper truncates
        td = env.reset()
        rows = []
        success = False
        for _ in range(math.ceil(max_steps / n_exec) + 1):
            with set_exploration_type(ExplorationType.DETERMINISTIC):
                td = actor(td)
            obs = td.get(K.SIM_STATE_KEY).numpy().astype(np.float64)
            ref = torch.as_tensor(_expert_chunk(sim_env, expert, obs, H), dtype=torch.float32)  # (H, A) raw
            row = {"rows": _panel_errors(panel, td, norm.normalize_action(ref)[None]),
                   "dist_to_goal": float(np.linalg.norm(obs[:3] - obs[36:39]))}
            rows.append(row)
            td = env.step(td)
            success = success or bool(td.get(("next", K.SUCCESS_KEY)).any())
            if bool(td.get(("next", "done")).any()):
                break
            td = td.get("next")
        env.close()
        per_episode.append({"episode": i, "success": success, "chunks": len(rows), "rows": rows})

    def mean_of(eps, name, key, sl=slice(None)):
        vals = [r["rows"][name][key] for e in eps for r in e["rows"][sl] if key in r["rows"][name]]
        return float(np.mean(vals)) if vals else None

    summary: dict[str, Any] = {"task": task, "episodes": episodes,
                               "success_rate": sum(e["success"] for e in per_episode) / episodes}
    for label, eps in (("failed", [e for e in per_episode if not e["success"]]),
                       ("succeeded", [e for e in per_episode if e["success"]])):
        summary[label] = None if not eps else {
            "n": len(eps),
            "final_hand_goal_dist": float(np.mean([e["rows"][-1]["dist_to_goal"] for e in eps])),
            # the approach (first 4 chunks) and what follows (the end game: near the goal, or stalled)
            "panel": {name: {part: {key: mean_of(eps, name, key, sl) for key in ("pred_mse", "recon_mse", "latent_err")}
                             for part, sl in (("first4", slice(0, 4)), ("after", slice(4, None)))}
                      for name in panel},
        }
    summary["per_episode"] = per_episode
    return summary


# ----------------------------------------------------------------------------------------------
# driver
# ----------------------------------------------------------------------------------------------
def _markdown(res: dict[str, Any]) -> str:
    rows = res["rows"]
    lines = ["# Latent root-cause measurements", "",
             f"{res['date']}; comparison folder `{res['compare_dir']}`, training seed {res['seed']}; "
             f"{res['num_chunks']} unpadded demonstration chunks (sampling seed {res['seed']}). "
             f"Command: `{res['command']}`.", "",
             "## Target statistics and decoder gain", "",
             "Normalised target = what the flow is trained on (after the policy's stored loc/scale). "
             "Gain: action MSE (normalised units, executed steps) per unit of isotropic error variance per "
             "target coordinate.", "",
             "| row | target | norm. std min / median / max | between-token share of variance | condition number | "
             "participation ratio | dims for 99% | gain | gain, top / bottom half of PCs |",
             "|---|---|---|---|---:|---:|---:|---:|---|"]
    for v, r in rows.items():
        if "latent_stats" not in r:
            continue
        s, g = r["latent_stats"], r["decoder_gain"]
        ns = s["normalised_std"]
        lines.append(f"| {v} | {s['shape'][0]}x{s['shape'][1]} | {ns['min']:.3f} / {ns['median']:.3f} / "
                     f"{ns['max']:.3f} | " + ", ".join(f"{b:.2f}" for b in s["between_token_share"])
                     + f" | {s['spectrum']['condition_number']:.3g} | {s['spectrum']['participation_ratio']:.2f} | "
                     f"{s['spectrum']['dims_for_99pct']} | {g['gain']:.4f} | {g['gain_top_half']:.4f} / "
                     f"{g['gain_bottom_half']:.4f} |")
    lines += ["", "## Context sensitivity (latent rows)", "",
              "| row | decode reads X_t | decode, shuffled X_t: max change | encoder reads X_t | "
              + " | ".join(f"frame +{k}: latent shift rms / decoded change" for k in res["offsets"]) + " | "
              + " | ".join(f"noise {s}: latent shift / decoded change" for s in res["noise"]) + " |",
              "|---|---|---:|---|" + "---|" * (len(res["offsets"]) + len(res["noise"]))]
    for v, r in rows.items():
        c = r.get("context")
        if c is None:
            continue
        cells = []
        for group, keys in (("nearby_frame", res["offsets"]), ("noise", res["noise"])):
            for k in keys:
                m = (c.get(group) or {}).get(str(k))
                cells.append("–" if m is None else f"{m['latent_shift_rms']:.3f} / {m['decoded_change_mse']:.4f}")
        lines.append(f"| {v} | {c['decode_reads_context']} | {c['decode_shuffled_context_max_abs_change']:.2g} | "
                     f"{c['encoder_reads_context']} | " + " | ".join(cells) + " |")
    lines += ["", "## Sampling: open-loop error per Euler steps and Z_0", "",
              "| row | steps | Z_0 = 0: target MSE / action MSE | Z_0 ~ N(0, I): target MSE / action MSE |"
              + (" reach-v3 action MSE, Z_0 = 0 |" if res["has_reach"] else ""),
              "|---|---:|---|---|" + ("---:|" if res["has_reach"] else "")]
    for v, r in rows.items():
        for s, m in r.get("sampling", {}).items():
            extra = (f" {m['zero']['action_mse_per_task'].get('reach-v3', float('nan')):.4f} |"
                     if res["has_reach"] else "")
            lines.append(f"| {v} | {s} | {m['zero']['target_mse']:.4f} / {m['zero']['action_mse']:.4f} | "
                         f"{m['random']['target_mse']:.4f} / {m['random']['action_mse']:.4f} |" + extra)
    if any("closed_loop" in r for r in rows.values()):
        names = list(rows)
        lines += ["", "## Closed loop: every row's chunk against the expert's chunk at the states a row visits", "",
                  "Driving row = the policy acting; at each of its chunk boundaries every row predicts (deterministic "
                  "sample, decoded) and, for latent rows, its autoencoder reconstructs the expert's chunk from "
                  "that state. MSE in normalised action units over the executed steps; first 4 chunks (the "
                  "approach) / the chunks after.", "",
                  "| driving row | task | success | episodes | final hand-goal distance | "
                  + " | ".join(f"{n}: prediction MSE" for n in names) + " | "
                  + " | ".join(f"{n}: reconstruction MSE" for n in names if rows[n].get("is_latent")) + " |",
                  "|---|---|---:|---:|---|" + "---|" * (len(names) + sum(bool(rows[n].get("is_latent")) for n in names))]

        def fmt(x):
            return "–" if x is None else f"{x:.4f}"

        for v, r in rows.items():
            for task, cl in (r.get("closed_loop") or {}).items():
                for label in ("failed", "succeeded"):
                    part = cl[label]
                    if part is None:
                        continue
                    pan = part["panel"]
                    cells = [f"{fmt(pan[n]['first4']['pred_mse'])} / {fmt(pan[n]['after']['pred_mse'])}" for n in names]
                    cells += [f"{fmt(pan[n]['first4']['recon_mse'])} / {fmt(pan[n]['after']['recon_mse'])}"
                              for n in names if rows[n].get("is_latent")]
                    lines.append(f"| {v} ({label}: {part['n']}) | {task} | {100 * cl['success_rate']:.0f}% | "
                                 f"{cl['episodes']} | {part['final_hand_goal_dist']:.3f} | " + " | ".join(cells) + " |")
    lines += _per_task_markdown(rows)
    return "\n".join(lines) + "\n"


def _read_json(path: Path) -> dict[str, Any]:
    return json.loads(Path(path).read_text())


def _per_task_markdown(rows: dict[str, Any]) -> list[str]:
    """One table per measure, tasks down, rows across (the layout that lets a row's cost be read per task)."""
    measured = {v: r["per_task"] for v, r in rows.items() if r.get("per_task")}
    if not measured:
        return []
    names = list(measured)
    tasks = list(next(iter(measured.values())))
    lines = ["", "## Per task: closed-loop success beside the reconstruction floor, stage-2 difficulty and decoder gain",
             "", "Same demonstration chunks for every row. Reconstruction and open-loop: action MSE in normalised "
             "units over the executed steps (open loop: `Z_0 = 0`, decoded). Flow loss: the stage-2 objective in "
             "the policy's normalised target units, averaged over 10 fixed flow times. Gain: action MSE per unit "
             "of isotropic normalised-target error."]
    measures = (("success", "closed-loop success, %", lambda x: "–" if x is None else f"{100 * x:.0f}"),
                ("reconstruction", "stage-1 reconstruction MSE", lambda x: f"{x:.4f}"),
                ("flow_loss", "stage-2 flow loss (normalised target)", lambda x: f"{x:.3f}"),
                ("open_loop", "open-loop decoded MSE", lambda x: f"{x:.4f}"),
                ("decoder_gain", "decoder gain", lambda x: f"{x:.3f}"))
    for key, title, fmt in measures:
        lines += ["", f"**{title}**", "", "| task | " + " | ".join(names) + " |", "|---|" + "---:|" * len(names)]
        for t in tasks:
            lines.append(f"| {t} | " + " | ".join(fmt(measured[v][t][key]) if t in measured[v] else "–"
                                                 for v in names) + " |")
        if key != "success":
            means = [sum(m[key] for m in measured[v].values()) / len(measured[v]) for v in names]
            lines.append("| mean | " + " | ".join(fmt(m) for m in means) + " |")
    return lines


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    from edar_rl.agent import load_agent_cached
    from edar_rl.data.format import EdarDataset
    from edar_rl.policies.instruction import make_instruction_encoder

    from edar_rl.data.training_batches import make_chunk_dataset, sample_batch

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--compare-dir", required=True)
    p.add_argument("--seed", type=int, default=0, help="training seed of the cells to measure (and sampling seed)")
    p.add_argument("--variants", nargs="+", default=list(_ROWS))
    p.add_argument("--num-chunks", type=int, default=1000)
    p.add_argument("--closed-loop-tasks", nargs="*", default=[])
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--max-episode-steps", type=int, default=500, help="closed-loop horizon (Meta-World's: 500)")
    p.add_argument("--closed-loop-only", action="store_true", help="skip the offline measurements (1-4)")
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    root = Path(args.compare_dir)
    cells = {v: root / "cells" / v / f"seed{args.seed}" for v in args.variants
             if (root / "cells" / v / f"seed{args.seed}" / "policy" / "agent").exists()}
    if not cells:
        raise FileNotFoundError(f"no trained cell for seed {args.seed} under {root / 'cells'} among {args.variants}")
    config = json.loads((root / "results.json").read_text())["config"] if (root / "results.json").exists() else {}
    data_dir = config.get("data_dir", root / "data")
    agents = {v: load_agent_cached(str(c / "policy" / "agent")) for v, c in cells.items()}
    first = next(iter(agents.values()))
    spec = first.context
    ds = make_chunk_dataset(data_dir, spec, chunk_size=first.chunk_size, seed=args.seed, progress=False)
    batch = sample_batch(ds, spec, 3 * args.num_chunks, torch.Generator().manual_seed(args.seed))
    batch = batch[~batch.get(K.ACTION_IS_PAD_KEY).any(-1)][: args.num_chunks]
    names = list(ds.tasks)
    instructions = make_instruction_encoder(**first.instruction).encode(list(ds.instructions)).float()
    frames = EdarDataset(data_dir).frames
    res: dict[str, Any] = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "compare_dir": str(root),
                           "seed": args.seed, "num_chunks": len(batch), "offsets": [2, 4, 8], "noise": [0.05, 0.1, 0.3],
                           "has_reach": "reach-v3" in names,
                           "command": "python benchmarks/latent_rootcause.py "
                                      + " ".join(argv if argv is not None else sys.argv[1:]), "rows": {}}
    for v, agent in agents.items():
        t0 = time.perf_counter()
        row: dict[str, Any] = {"is_latent": agent.edar is not None}
        if not args.closed_loop_only:
            row["latent_stats"] = latent_stats(agent, batch)
            row["decoder_gain"] = decoder_gain(agent, batch)
            if spec.kind == "sim_state":
                row["context"] = context_sensitivity(agent, batch, frames, spec, offsets=res["offsets"],
                                                     noise=res["noise"])
            row["sampling"] = sampling(agent, batch, instructions, task_names=names)
            cell_json = cells[v] / "cell.json"
            success = dict(_read_json(cell_json)["per_task"]) if cell_json.exists() else None
            row["per_task"] = per_task(agent, batch, instructions, names, success=success, seed=args.seed)
        if args.closed_loop_tasks:
            row["closed_loop"] = {t: closed_loop(agent, t, episodes=args.episodes, panel=agents,
                                                 max_steps=args.max_episode_steps)
                                  for t in args.closed_loop_tasks}
        row["seconds"] = time.perf_counter() - t0
        res["rows"][v] = row
    md = _markdown(res)
    Path(args.out).mkdir(parents=True, exist_ok=True)
    for name, text in (("rootcause.json", json.dumps(res, indent=1)), ("rootcause.md", md)):
        (Path(args.out) / name).write_text(text)
    print(md)
    return res


if __name__ == "__main__":
    main()
