"""Environment benchmark: env steps/s per simulator family, with and without cameras.

Measures, on this machine's CPU, random-action steps/s of:

1. **Meta-World** (``reach-v3`` and ``pick-place-v3``): the raw simulator (``SawyerXYZEnv.step``,
   no TorchRL), our :class:`~edar_rl.envs.MetaWorldEnv` without cameras, and with the two corner
   cameras at 64 and 128 px under the fast render settings (MSAA, shadows, reflections off) and
   the simulator's default quality;
2. the **render switch**: steps/s when only one step in 8 renders (a chunk executor executing
   8 actions per policy call and rendering at the chunk boundary);
3. **CALVIN** and **LIBERO** with and without cameras, when their simulators are importable in
   this environment (otherwise the JSON says they were not measured and why).

Writes ``bench_envs.json`` and ``bench_envs.md`` under ``--out``.

Run::

    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_envs.py            # ~2 min on 2 cores
    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_envs.py --quick    # smoke run, ~30 s
    # LIBERO in its own venv (see edar_rl/envs/libs/libero.py), from the checkout:
    PYTHONPATH=. MUJOCO_GL=egl .venv-libero/bin/python benchmarks/bench_envs.py --families libero
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import logging
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import torch

logger = logging.getLogger("bench_envs")


def _rate(step, n: int, warmup: int = 5) -> float:
    for _ in range(warmup):
        step()
    t0 = time.perf_counter()
    for _ in range(n):
        step()
    return n / (time.perf_counter() - t0)


def _torchrl_stepper(env, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    state = {"td": env.reset()}

    def step():
        td = state["td"]
        low, high = env.action_spec.space.low, env.action_spec.space.high
        td["action"] = low + (high - low) * torch.rand(env.action_spec.shape, generator=gen)
        td = env.step(td)
        nxt = td["next"]
        state["td"] = env.reset() if nxt["done"].any() else env.step_mdp(td)

    return step


def bench_metaworld(n: int, tasks: list[str]) -> list[dict]:
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    from edar_rl.envs.libs.metaworld import MetaWorldEnv, metaworld_goals

    rows = []
    for task in tasks:
        raw = ALL_V3_ENVIRONMENTS[task]()
        raw.set_task(metaworld_goals(task)[0])
        raw.reset()
        rng = np.random.default_rng(0)

        def raw_step():
            _, _, _, truncated, _ = raw.step(rng.uniform(-1, 1, 4).astype(np.float32))
            if truncated:
                raw.reset()

        rows.append(dict(family="metaworld", task=task, config="raw simulator, no TorchRL", steps_per_s=_rate(raw_step, n)))
        configs = [
            ("no cameras", dict(render=False), n),
            ("2 cams 64 px, fast", dict(image_size=64), n // 4),
            ("2 cams 128 px, fast", dict(image_size=128), n // 4),
            ("2 cams 64 px, default quality", dict(image_size=64, render_quality="default"), max(n // 40, 5)),
        ]
        for name, kwargs, steps in configs:
            env = MetaWorldEnv(task, **kwargs)
            rows.append(dict(family="metaworld", task=task, config=name, steps_per_s=_rate(_torchrl_stepper(env), steps)))
            env.close()
        # chunk executor: 8 actions per policy call, pixels only at the chunk boundary
        env = MetaWorldEnv(task, image_size=128)
        inner = _torchrl_stepper(env)
        count = {"i": 0}

        def chunked():
            env.set_render_images(count["i"] % 8 == 7)
            count["i"] += 1
            inner()

        rows.append(
            dict(family="metaworld", task=task, config="2 cams 128 px, render 1 step in 8", steps_per_s=_rate(chunked, n // 2))
        )
        env.close()
        logger.info("metaworld %s done", task)
    return rows


def bench_calvin(n: int) -> list[dict]:
    from edar_rl.envs.libs.calvin import CalvinEnv

    rows = []
    for name, kwargs, steps in [("no cameras", dict(render=False), n), ("static+gripper 64 px", dict(image_size=64), n // 10)]:
        env = CalvinEnv(None, **kwargs)
        rows.append(dict(family="calvin", task="free play", config=name, steps_per_s=_rate(_torchrl_stepper(env), steps)))
        env.close()
    return rows


def bench_libero(n: int) -> list[dict]:
    from edar_rl.envs.libs.libero import LiberoEnv

    rows = []
    env = LiberoEnv("libero_spatial", 0, image_size=128)
    steps = max(n // 20, 5)
    rows.append(dict(family="libero", task="libero_spatial/0", config="2 cams 128 px, fast", steps_per_s=_rate(_torchrl_stepper(env), steps, warmup=2)))
    env.set_render_images(False)
    rows.append(dict(family="libero", task="libero_spatial/0", config="no cameras (render switch off)", steps_per_s=_rate(_torchrl_stepper(env), steps, warmup=2)))
    env.close()
    env = LiberoEnv("libero_spatial", 0, image_size=128, render_quality="default")
    rows.append(dict(family="libero", task="libero_spatial/0", config="2 cams 128 px, default quality", steps_per_s=_rate(_torchrl_stepper(env), steps, warmup=2)))
    env.close()
    return rows


def write_markdown(result: dict, path: Path) -> None:
    lines = [
        "# Environment steps/s",
        "",
        f"Machine: {result['machine']}; torch {result['torch']}; {result['threads']} torch threads; "
        f"MUJOCO_GL={result['mujoco_gl']}; 1-min load average {result['load_average_before']:.1f} before, "
        f"{result['load_average_after']:.1f} after (shared machine). Random actions, one env, one process. "
        "Command: `" + result["command"] + "`.",
        "",
        "| family | task | configuration | steps/s |",
        "|---|---|---|---:|",
    ]
    for row in result["rows"]:
        lines.append(f"| {row['family']} | {row['task']} | {row['config']} | {row['steps_per_s']:.1f} |")
    if result["not_measured"]:
        lines += ["", "Not measured:", ""]
        lines += [f"- **{k}**: {v}" for k, v in result["not_measured"].items()]
    path.write_text("\n".join(lines) + "\n")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer steps and one Meta-World task")
    parser.add_argument("--steps", type=int, default=400, help="steps per state-only measurement")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "envs")
    parser.add_argument(
        "--families",
        default="metaworld,calvin,libero",
        help="comma-separated; LIBERO lives in its own venv, so run it there with --families libero",
    )
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    n = 100 if args.quick else args.steps
    tasks = ["reach-v3"] if args.quick else ["reach-v3", "pick-place-v3"]
    load_before = os.getloadavg()[0]
    families = args.families.split(",")
    rows, not_measured = [], {}
    if "metaworld" in families:
        if importlib.util.find_spec("metaworld") is not None:
            rows += bench_metaworld(n, tasks)
        else:
            not_measured["metaworld"] = "metaworld is not installed in this environment"
    if "calvin" in families:
        if importlib.util.find_spec("calvin_env") is not None:
            rows += bench_calvin(n)
        else:
            not_measured["calvin"] = "calvin_env is not installed in this environment (see edar_rl/envs/libs/calvin.py)"
    if "libero" in families:
        if importlib.util.find_spec("libero") is not None:
            rows += bench_libero(n)
        else:
            not_measured["libero"] = (
                "LIBERO needs its own environment (mujoco 3.3.7, numpy<2); run this script there with --families libero"
            )
    result = dict(
        machine=f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs",
        torch=torch.__version__,
        threads=torch.get_num_threads(),
        mujoco_gl=os.environ.get("MUJOCO_GL"),
        # the machine is shared: the 1-minute load average says how much else was running
        load_average_before=load_before,
        load_average_after=os.getloadavg()[0],
        command=f"MUJOCO_GL=egl {Path(sys.executable).parent.parent.name}/bin/python benchmarks/bench_envs.py"
        + (" --quick" if args.quick else "")
        + (f" --families {args.families}" if args.families != "metaworld,calvin,libero" else ""),
        rows=rows,
        not_measured=not_measured,
    )
    args.out.mkdir(parents=True, exist_ok=True)
    stem = "bench_envs" + ("" if args.families == "metaworld,calvin,libero" else "_" + "_".join(families))
    stem += "_quick" if args.quick else ""
    (args.out / f"{stem}.json").write_text(json.dumps(result, indent=2) + "\n")
    write_markdown(result, args.out / f"{stem}.md")
    print((args.out / f"{stem}.md").read_text())


if __name__ == "__main__":
    main()
