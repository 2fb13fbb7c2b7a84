"""CALVIN long-horizon evaluation: 1000 chains of 5 instructions, as the official benchmark.

This is our own re-implementation of the logic of
``calvin_models/calvin_agent/evaluation/multistep_sequences.py`` and
``evaluation/utils.py::get_env_state_for_initial_condition`` from
https://github.com/mees/calvin (``calvin_agent`` cannot be installed on a modern
stack: torch 1.13 pin, and ``pyhash`` does not build on Python 3.11). It
reproduces the official chains exactly — the tests pin the first chains and a
digest of all 1000 against the values the original code produces:

* **Symbolic scene states.** ``led``, ``lightbulb``, ``slider``, ``drawer``, the
  place of each block (``table``, ``slider_left``, ``slider_right``, later also
  ``drawer``, ``grasped``, ``stacked_top``/``stacked_bottom``) and ``grasped``.
  The initial states are all combinations of the first eight with one or two
  blocks on the table, at most one block per slider side, and nothing grasped.
* **Subtasks as transitions.** Each of the 34 subtasks is a list of
  ``(condition, effect)`` pairs on that state; a chain is *valid* if each of its
  five subtasks applies in exactly one way, and its subtasks belong to five
  different categories (no "open then close the drawer").
* **Sampling.** The 1000 chains are split over the initial states
  (``np.array_split`` sizes); for initial state ``i``, a legacy
  ``RandomState(i)`` draws 5 distinct subtasks (``choice(..., replace=False)``)
  until enough valid chains are found; the ``(state, chain)`` list is then
  shuffled with ``RandomState(0)``.
* **Initial poses.** A symbolic state becomes ``(robot_obs, scene_obs)`` with the
  fixed robot pose and block positions of the original; the two table slots
  are shuffled and the block yaws drawn from a ``RandomState`` seeded with
  pyhash's ``fnv1_32()`` of ``str(state.values())`` — FNV-1 32-bit with initial
  value 0 (pyhash's default seed, *not* the FNV offset basis) over the string's
  UTF-16-LE bytes (what pyhash hashes for a Python 3 ``str`` on Linux).

Evaluation (``evaluate_policy.py``): the env is reset once per chain to the
chain's initial state; each subtask then runs from the scene the previous one
left, for at most 360 simulator steps, with CALVIN's task oracle checked at
every step (relative to the scene at the start of the subtask); the chain stops
at the first failure. Reported: the fraction of chains with at least ``k``
completed subtasks for ``k = 1..5`` ("1/5 … 5/5") and the average number
completed ("Avg. Len.").

Env contract (met by :class:`edar_rl.envs.libs.calvin.CalvinWrapper`, possibly
under transforms): ``env.reset(robot_obs=..., scene_obs=..., subtask=...,
episode_index=...)`` starts a chain; the innermost env's
``set_subtask(subtask)`` starts the next subtask from the current scene (its
observation then goes through every transform's reset hook, as
:class:`~torchrl.envs.TransformedEnv` does on reset); the env truncates after
``max_episode_steps`` (360) simulator steps per subtask and emits a boolean
``success``, terminating on it.

Examples:
    >>> from edar_rl.eval.calvin import get_sequences
    >>> state, chain = get_sequences(1000)[0]
    >>> chain
    ('rotate_blue_block_right', 'move_slider_right', 'lift_red_block_slider', 'place_in_slider', 'turn_off_lightbulb')
"""

from __future__ import annotations

import base64
import functools
import itertools
import json
import logging
from collections import Counter
from collections.abc import Callable, Collection, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from edar_rl.eval.runner import (
    EpisodeSpec,
    _frames,
    _reset_policy,
    _rollout_stats,
    _seed_everything,
    run_episodes,
    save_video,
    write_results,
)
from edar_rl.keys import IMAGE_KEY, SUCCESS_KEY

__all__ = [
    "TASK_CATEGORIES",
    "TASK_TRANSITIONS",
    "STATE_VARIABLES",
    "NUM_SEQUENCES",
    "EP_LEN",
    "fnv1_32",
    "initial_states",
    "check_sequence",
    "get_sequences",
    "generate_sequences",
    "encode_chains",
    "decode_chains",
    "initial_condition_to_obs",
    "calvin_chain_specs",
    "run_chain",
    "aggregate_calvin",
    "calvin_markdown",
    "evaluate_calvin",
]

logger = logging.getLogger(__name__)

#: Chains in the official evaluation.
NUM_SEQUENCES = 1000
#: Simulator steps per subtask in the official evaluation.
EP_LEN = 360
#: Subtasks per chain.
CHAIN_LEN = 5

_COLORS = ("red", "blue", "pink")
_SIDES = ("right", "left")

#: The symbolic state variables, in the original's order (it matters: the
#: pose seed hashes ``str(state.values())``), with the initial-state domains.
STATE_VARIABLES: dict[str, tuple] = {
    "led": (0, 1),
    "lightbulb": (0, 1),
    "slider": ("right", "left"),
    "drawer": ("closed", "open"),
    "red_block": ("table", "slider_right", "slider_left"),
    "blue_block": ("table", "slider_right", "slider_left"),
    "pink_block": ("table", "slider_right", "slider_left"),
    "grasped": (0,),
}


def _block(color: str) -> str:
    return f"{color}_block"


def _build_transitions() -> dict[str, list[tuple[dict, dict]]]:
    """The 34 subtasks as ``(condition, effect)`` lists; key order is the original's.

    The order of the keys is what the sampler draws from, so it must not change.
    A condition value that is a tuple means "any of these".
    """
    t: dict[str, list[tuple[dict, dict]]] = {}
    for verb in ("rotate", "push"):
        for c in _COLORS:
            for side in _SIDES:
                # Rotating/pushing leaves the block on the table.
                t[f"{verb}_{c}_block_{side}"] = [({_block(c): "table", "grasped": 0}, {_block(c): "table"})]
    t["move_slider_left"] = [({"slider": "right", "grasped": 0}, {"slider": "left"})]
    t["move_slider_right"] = [({"slider": "left", "grasped": 0}, {"slider": "right"})]
    t["open_drawer"] = [({"drawer": "closed", "grasped": 0}, {"drawer": "open"})]
    t["close_drawer"] = [({"drawer": "open", "grasped": 0}, {"drawer": "closed"})]
    for c in _COLORS:
        b, lifted = _block(c), {_block(c): "grasped", "grasped": 1}
        t[f"lift_{c}_block_table"] = [({b: "table", "grasped": 0}, dict(lifted))]
        # A block in one half of the cabinet is reachable only with the door on the other side.
        t[f"lift_{c}_block_slider"] = [
            ({b: "slider_left", "slider": "right", "grasped": 0}, dict(lifted)),
            ({b: "slider_right", "slider": "left", "grasped": 0}, dict(lifted)),
        ]
        t[f"lift_{c}_block_drawer"] = [({b: "drawer", "drawer": "open", "grasped": 0}, dict(lifted))]
    # Placing into the cabinet goes to the open half (the one the door does not cover).
    t["place_in_slider"] = [
        ({_block(c): "grasped", "slider": side, "grasped": 1}, {_block(c): f"slider_{side}", "grasped": 0})
        for c in _COLORS
        for side in _SIDES
    ]
    t["place_in_drawer"] = [
        ({_block(c): "grasped", "drawer": "open", "grasped": 1}, {_block(c): "drawer", "grasped": 0})
        for c in _COLORS
    ]
    pairs = [(top, bottom) for top in _COLORS for bottom in _COLORS if bottom != top]
    t["stack_block"] = [
        (
            {_block(top): "grasped", _block(bottom): "table", "grasped": 1},
            {_block(top): "stacked_top", _block(bottom): "stacked_bottom", "grasped": 0},
        )
        for top, bottom in pairs
    ]
    t["unstack_block"] = [
        (
            {_block(top): "stacked_top", _block(bottom): "stacked_bottom", "grasped": 0},
            {_block(top): "table", _block(bottom): "table"},
        )
        for top, bottom in pairs
    ]
    for thing in ("lightbulb", "led"):
        t[f"turn_on_{thing}"] = [({thing: 0, "grasped": 0}, {thing: 1})]
        t[f"turn_off_{thing}"] = [({thing: 1, "grasped": 0}, {thing: 0})]
    # Pushing a block into the drawer needs the two other blocks out of the way (in the cabinet).
    t["push_into_drawer"] = []
    for c in _COLORS:
        others = {_block(o): ("slider_right", "slider_left") for o in _COLORS if o != c}
        cond = {_block(c): "table", **others, "drawer": "open", "grasped": 0}
        t["push_into_drawer"].append((cond, {_block(c): "drawer", "grasped": 0}))
    return t


#: Subtask -> list of ``(condition, effect)``; a tuple value in a condition means "any of".
TASK_TRANSITIONS: dict[str, list[tuple[dict, dict]]] = _build_transitions()

#: Subtask -> category; a chain never repeats a category.
TASK_CATEGORIES: dict[str, int] = {
    **{f"{v}_{c}_block_{s}": 1 for v in ("rotate", "push") for c in _COLORS for s in _SIDES},
    "move_slider_left": 2,
    "move_slider_right": 2,
    "open_drawer": 3,
    "close_drawer": 3,
    **{f"lift_{c}_block_table": 4 for c in _COLORS},
    **{f"lift_{c}_block_slider": 5 for c in _COLORS},
    **{f"lift_{c}_block_drawer": 6 for c in _COLORS},
    "place_in_slider": 7,
    "place_in_drawer": 7,
    "turn_on_lightbulb": 8,
    "turn_off_lightbulb": 8,
    "turn_on_led": 8,
    "turn_off_led": 8,
    "push_into_drawer": 9,
    "stack_block": 10,
    "unstack_block": 11,
}


def _holds(state: Mapping[str, Any], condition: Mapping[str, Any]) -> bool:
    return all((state[k] in v) if isinstance(v, tuple) else (state[k] == v) for k, v in condition.items())


def _successors(state: Mapping[str, Any], task: str) -> list[dict]:
    return [{**state, **effect} for cond, effect in TASK_TRANSITIONS[task] if _holds(state, cond)]


def check_sequence(state: Mapping[str, Any], sequence: Sequence[str]) -> bool:
    """A chain is valid if every subtask applies in exactly one way and no category repeats.

    Args:
        state: symbolic initial state.
        sequence: subtask names.

    Returns:
        Whether the official generator would accept the chain.
    """
    for task in sequence:
        nxt = _successors(state, task)
        if len(nxt) != 1:
            return False
        state = nxt[0]
    cats = [TASK_CATEGORIES[t] for t in sequence]
    return len(set(cats)) == len(cats)


def initial_states() -> list[dict]:
    """The symbolic initial states: one or two blocks on the table, at most one per slider half."""
    out = []
    for values in itertools.product(*STATE_VARIABLES.values()):
        places = list(values)
        if places.count("table") in (1, 2) and places.count("slider_right") < 2 and places.count("slider_left") < 2:
            out.append(dict(zip(STATE_VARIABLES, values)))
    return out


def _chains_for_state(state: dict, n: int, rng_seed: int) -> list[tuple[str, ...]]:
    rng = np.random.RandomState(rng_seed)
    names = list(TASK_TRANSITIONS)
    cats = [TASK_CATEGORIES[t] for t in names]
    chains: list[tuple[str, ...]] = []
    while len(chains) < n:
        # Legacy RandomState.choice(names, 5, replace=False) is permutation(len)[:5] — the
        # same draws, 6x cheaper; the generator rejects most draws, so this loop is the cost.
        idx = rng.permutation(len(names))[:CHAIN_LEN].tolist()
        if len({cats[i] for i in idx}) < CHAIN_LEN:  # cheap rejection first; same verdict
            continue
        seq = tuple(names[i] for i in idx)
        if check_sequence(state, seq):
            chains.append(seq)
    return chains


@functools.lru_cache(maxsize=4)
def _generate(num_sequences: int) -> tuple:
    states = initial_states()
    counts = [len(part) for part in np.array_split(np.arange(num_sequences), len(states))]
    pairs: list[tuple[dict, tuple[str, ...]]] = []
    for i, (state, n) in enumerate(zip(states, counts)):
        pairs.extend((state, seq) for seq in _chains_for_state(state, n, i))
    np.random.RandomState(0).shuffle(pairs)
    return tuple((json.dumps(s), seq) for s, seq in pairs)


def generate_sequences(num_sequences: int = NUM_SEQUENCES) -> list[tuple[dict, tuple[str, ...]]]:
    """Run the generator: ``[(initial_state, (5 subtask names)), ...]``.

    Rejection sampling makes this take a minute of CPU for 1000 chains (the
    original spreads it over a process pool); :func:`get_sequences` reads the
    official 1000 from a table this function produced.

    Args:
        num_sequences: number of chains asked for (a different number gives a
            different list, not a prefix).

    Returns:
        Fresh copies (safe to mutate) of ``(state dict, subtask tuple)`` pairs.
    """
    return [(json.loads(s), seq) for s, seq in _generate(int(num_sequences))]


def encode_chains(chains: Sequence[tuple[Mapping[str, Any], Sequence[str]]]) -> str:
    """Pack chains as base64 of 6 bytes each: initial-state index, then 5 subtask indices."""
    states = [json.dumps(s) for s in initial_states()]
    names = list(TASK_TRANSITIONS)
    raw = bytearray()
    for state, seq in chains:
        raw.append(states.index(json.dumps({k: state[k] for k in STATE_VARIABLES})))
        raw.extend(names.index(t) for t in seq)
    return base64.b64encode(bytes(raw)).decode()


def decode_chains(text: str) -> list[tuple[dict, tuple[str, ...]]]:
    """Inverse of :func:`encode_chains`."""
    states, names = initial_states(), list(TASK_TRANSITIONS)
    raw = base64.b64decode(text)
    step = CHAIN_LEN + 1
    return [
        (dict(states[raw[i]]), tuple(names[j] for j in raw[i + 1 : i + step])) for i in range(0, len(raw), step)
    ]


def get_sequences(num_sequences: int = NUM_SEQUENCES) -> list[tuple[dict, tuple[str, ...]]]:
    """The official evaluation chains: ``[(initial_state, (5 subtask names)), ...]``.

    For the official 1000 this reads the table :func:`generate_sequences`
    produced (``edar_rl/eval/_calvin_chains.py``; a slow test regenerates and
    compares it); other numbers run the generator.

    Args:
        num_sequences: number of chains the generator is asked for (the official
            evaluation uses 1000; a smaller number gives a *different* list — to
            evaluate on fewer chains, take a prefix of the 1000 as
            :func:`calvin_chain_specs` does).

    Returns:
        Fresh copies (safe to mutate) of ``(state dict, subtask tuple)`` pairs.
    """
    if int(num_sequences) == NUM_SEQUENCES:
        from edar_rl.eval._calvin_chains import OFFICIAL_CHAINS

        return decode_chains(OFFICIAL_CHAINS)
    return generate_sequences(num_sequences)


def fnv1_32(text: str, seed: int = 0) -> int:
    """pyhash's ``fnv1_32()(text)``: FNV-1, 32 bit, initial value ``seed``, over UTF-16-LE bytes.

    Args:
        text: the string.
        seed: initial hash value (pyhash's default is 0).

    Returns:
        The 32-bit hash.
    """
    h = seed & 0xFFFFFFFF
    for byte in text.encode("utf-16-le"):
        h = ((h * 0x01000193) & 0xFFFFFFFF) ^ byte
    return h


# Fixed robot pose and block slots of the evaluation scene (calvin_agent's evaluation utils).
_ROBOT_OBS = np.array(
    [
        0.02586889, -0.2313129, 0.5712808, 3.09045411, -0.02908596, 1.50013585, 0.07999963,
        -1.21779124, 1.03987629, 2.11978254, -2.34205014, -0.87015899, 1.64119093, 0.55344928, 1.0,
    ]
)  # fmt: skip
_SLIDER_LEFT = np.array([-2.40851662e-01, 9.24044687e-02, 4.60990009e-01])
_SLIDER_RIGHT = np.array([7.03416330e-02, 9.24044687e-02, 4.60990009e-01])
_TABLE_SLOTS = (
    np.array([5.00000896e-02, -1.20000177e-01, 4.59990009e-01]),
    np.array([2.29995412e-01, -1.19995140e-01, 4.59990010e-01]),
)
_YAW_RANGE = (np.pi / 2 - np.pi / 8, np.pi / 2 + np.pi / 8)


def initial_condition_to_obs(state: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """``(robot_obs [15], scene_obs [24])`` for a symbolic initial state.

    ``scene_obs`` layout: slider, drawer, button, switch, lightbulb, led, then
    position + euler of the red, blue and pink blocks.

    Args:
        state: a symbolic initial state (keys of :data:`STATE_VARIABLES`).

    Returns:
        The robot and scene observations ``CalvinWrapper.reset`` accepts.
    """
    missing = [k for k in STATE_VARIABLES if k not in state]
    if missing:
        raise KeyError(f"Initial state lacks {missing}; keys present: {sorted(state)}.")
    canonical = {k: state[k] for k in STATE_VARIABLES}  # the hash reads values in this order
    rng = np.random.RandomState(fnv1_32(str(canonical.values())))
    slots = list(_TABLE_SLOTS)
    rng.shuffle(slots)

    scene = np.zeros(24)
    scene[0] = 0.28 if canonical["slider"] == "left" else 0.0
    scene[1] = 0.22 if canonical["drawer"] == "open" else 0.0
    scene[3] = 0.088 if canonical["lightbulb"] == 1 else 0.0  # the switch is up when the bulb is on
    scene[4] = canonical["lightbulb"]
    scene[5] = canonical["led"]
    cabinet = {"slider_right": _SLIDER_RIGHT, "slider_left": _SLIDER_LEFT}

    def place(color: str, table_slot: np.ndarray) -> np.ndarray:
        return cabinet.get(canonical[_block(color)], table_slot)

    # The red block takes the first table slot; blue the second if red is on the table; pink the second.
    scene[6:9] = place("red", slots[0])
    scene[11] = rng.uniform(*_YAW_RANGE)
    scene[12:15] = place("blue", slots[1] if canonical["red_block"] == "table" else slots[0])
    scene[17] = rng.uniform(*_YAW_RANGE)
    scene[18:21] = place("pink", slots[1])
    scene[23] = rng.uniform(*_YAW_RANGE)
    return _ROBOT_OBS.copy(), scene


# ----------------------------------------------------------------------------- running chains
def calvin_chain_specs(
    num_chains: int = NUM_SEQUENCES, *, seed: int = 0, max_steps: int = EP_LEN, task: str = "calvin"
) -> list[EpisodeSpec]:
    """Work items for the first ``num_chains`` of the official 1000 chains.

    Args:
        num_chains: how many chains (a prefix of the official list; 1000 for the
            official number).
        seed: seed of chain 0 (chain ``i`` uses ``seed + i``, for the policy's RNG).
        max_steps: policy-step cap per subtask (the env truncates at 360 simulator steps).
        task: the ``task`` passed to the env factory.

    Returns:
        One :class:`~edar_rl.eval.runner.EpisodeSpec` per chain, its payload the
        symbolic initial state and the subtask names.
    """
    if not 1 <= num_chains <= NUM_SEQUENCES:
        raise ValueError(f"num_chains must be in [1, {NUM_SEQUENCES}], got {num_chains}.")
    chains = get_sequences(NUM_SEQUENCES)[:num_chains]
    return [
        EpisodeSpec(task, i, seed + i, max_steps, payload={"initial_state": st, "sequence": list(seq)})
        for i, (st, seq) in enumerate(chains)
    ]


def _start_next_subtask(env, subtask: str) -> TensorDictBase:
    """Start ``subtask`` from the current scene and pass the observation through every transform's reset."""
    if isinstance(env, TransformedEnv):
        inner = _start_next_subtask(env.base_env, subtask)
        return env.transform._reset(inner.empty(), inner)
    set_subtask = getattr(env, "set_subtask", None)
    if set_subtask is None:
        raise TypeError(
            f"CALVIN chains need an env with set_subtask(subtask) (CalvinWrapper, possibly under "
            f"TransformedEnv); got {type(env).__name__}, which has none."
        )
    return set_subtask(subtask)


def run_chain(
    spec: EpisodeSpec,
    env_factory: Callable[..., Any],
    policy: Callable[[TensorDictBase], TensorDictBase],
    *,
    video_path: str | None = None,
    image_key=IMAGE_KEY,
    success_key=SUCCESS_KEY,
) -> dict:
    """Run one 5-instruction chain; stop at the first failed subtask.

    Args:
        spec: a chain item from :func:`calvin_chain_specs`.
        env_factory: ``env_factory(task, episode_index, seed) -> env`` meeting the
            contract in the module docstring.
        policy: the acting policy (reset before every subtask, as the original
            calls ``model.reset()``).
        video_path: film the whole chain there.
        image_key: frames for the video.
        success_key: the subtask success entry.

    Returns:
        ``completed`` (0..5), ``success`` (all 5), ``length``/``env_steps``
        (totals), ``subtasks`` (per attempted subtask: name, success, length,
        env_steps), plus the chain's ``initial_state`` and ``sequence``.
    """
    if not spec.payload or "sequence" not in spec.payload or "initial_state" not in spec.payload:
        raise KeyError(f"CALVIN chain item {spec.describe()} needs payload keys 'initial_state' and 'sequence'.")
    sequence = list(spec.payload["sequence"])
    robot_obs, scene_obs = initial_condition_to_obs(spec.payload["initial_state"])
    _seed_everything(spec.seed)
    env = env_factory(spec.task, spec.episode_index, spec.seed)
    subtasks, frames = [], []
    try:
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            for i, subtask in enumerate(sequence):
                if i == 0:
                    td = env.reset(
                        robot_obs=robot_obs, scene_obs=scene_obs, subtask=subtask, episode_index=spec.episode_index
                    )
                else:
                    td = _start_next_subtask(env, subtask)
                _reset_policy(policy)
                rollout = env.rollout(
                    spec.max_steps, policy, auto_reset=False, tensordict=td, break_when_any_done=True,
                    auto_cast_to_device=True,
                )
                stats = _rollout_stats(rollout, success_key=success_key)
                subtasks.append(
                    {"subtask": subtask, "success": stats["success"], "length": stats["length"],
                     "env_steps": stats["env_steps"]}
                )
                if video_path is not None:
                    frames.append(_frames(rollout, image_key))
                if not stats["success"]:
                    break  # the official protocol stops the chain at the first failure
        completed = sum(1 for s in subtasks if s["success"])
        rec = {
            "success": completed == len(sequence),
            "completed": completed,
            "length": sum(s["length"] for s in subtasks),
            "env_steps": sum(s["env_steps"] for s in subtasks),
            "subtasks": subtasks,
            "initial_state": dict(spec.payload["initial_state"]),
            "sequence": sequence,
        }
        if video_path is not None:
            rec["video"] = str(save_video(np.concatenate(frames, 0), video_path))
    finally:
        env.close()
    return rec


def aggregate_calvin(records: Sequence[Mapping[str, Any]]) -> dict:
    """Chain success rates 1/5 … 5/5, average length and per-subtask success.

    Args:
        records: chain records (``completed``, ``subtasks``).

    Returns:
        ``{"chain_sr": {"1": ..., ..., "5": ...}, "avg_len": ..., "task_info":
        {subtask: {"success", "total"}}, "num_chains": n, "errors": n}`` —
        ``chain_sr[k]`` is the fraction of chains that completed at least ``k``
        subtasks in a row (the official ``count_success``).
    """
    n = len(records)
    completed = [int(r.get("completed", 0)) for r in records]
    chain_sr = {str(k): (sum(c >= k for c in completed) / n if n else float("nan")) for k in range(1, CHAIN_LEN + 1)}
    ok, total = Counter(), Counter()
    for r in records:
        for s in r.get("subtasks", []):
            total[s["subtask"]] += 1
            ok[s["subtask"]] += int(bool(s["success"]))
    return {
        "chain_sr": chain_sr,
        "avg_len": sum(completed) / n if n else float("nan"),
        "task_info": {t: {"success": ok[t], "total": total[t]} for t in sorted(total)},
        "num_chains": n,
        "errors": sum(1 for r in records if "error" in r),
    }


def calvin_markdown(summary: Mapping[str, Any], *, title: str = "CALVIN") -> str:
    """The paper-style row (1/5 … 5/5, Avg. Len.) plus per-subtask success."""
    sr = summary["chain_sr"]
    lines = [
        f"## {title}",
        "",
        "| 1/5 | 2/5 | 3/5 | 4/5 | 5/5 | Avg. Len. |",
        "|---|---|---|---|---|---|",
        "| " + " | ".join(f"{100 * sr[str(k)]:.1f}" for k in range(1, 6)) + f" | {summary['avg_len']:.2f} |",
        "",
        f"{summary['num_chains']} chains of 5 instructions"
        + (f", {summary['errors']} ended in an env error (counted as failures)" if summary["errors"] else "")
        + ".",
        "",
        "| subtask | success | attempts | rate (%) |",
        "|---|---|---|---|",
    ]
    for t, info in summary["task_info"].items():
        lines.append(f"| {t} | {info['success']} | {info['total']} | {100 * info['success'] / info['total']:.1f} |")
    return "\n".join(lines) + "\n"


def evaluate_calvin(
    env_factory: Callable[..., Any],
    *,
    policy: Callable | None = None,
    policy_factory: Callable[[str], Any] | None = None,
    num_chains: int = NUM_SEQUENCES,
    seed: int = 0,
    max_steps: int = EP_LEN,
    num_workers: int = 1,
    backend: Literal["process", "ray"] = "process",
    out_dir: str | Path | None = None,
    overwrite: bool = False,
    episode_timeout_s: float = 3600.0,
    max_retries: int = 1,
    on_error: Literal["raise", "record"] = "raise",
    video_episodes: Collection[int] = (),
    progress: bool = False,
) -> dict:
    """Evaluate a policy on CALVIN's multi-step chains (see the module docstring).

    Args:
        env_factory: picklable ``env_factory(task, episode_index, seed)``, e.g.
            building ``CalvinEnv(scene="calvin_scene_D", ...)`` plus the policy's
            transforms. One env per process (pybullet).
        policy: picklable policy (exclusive with ``policy_factory``).
        policy_factory: picklable ``task -> policy`` (called with ``"calvin"``).
        num_chains: a prefix of the official 1000 chains.
        seed: seed of chain 0.
        max_steps: policy-step cap per subtask.
        num_workers: worker processes (``0``: in-process).
        backend: ``"process"`` or ``"ray"``.
        out_dir: ``episodes.jsonl`` (one line per chain), ``results.json``,
            ``results.md``, ``videos/``; a rerun resumes.
        overwrite: discard earlier results.
        episode_timeout_s: wall-clock limit per chain.
        max_retries: retries of a chain whose env raised/crashed/timed out.
        on_error: ``"raise"`` or ``"record"``.
        video_episodes: chain indices to film.
        progress: tqdm progress bar.

    Returns:
        :func:`aggregate_calvin`'s summary plus ``"episodes"`` (every chain record).
    """
    specs = calvin_chain_specs(num_chains, seed=seed, max_steps=max_steps)
    protocol = {"benchmark": "calvin", "num_chains": num_chains, "seed": seed, "max_steps": max_steps}
    records = run_episodes(
        specs,
        env_factory,
        policy=policy,
        policy_factory=policy_factory,
        episode_fn=run_chain,
        num_workers=num_workers,
        backend=backend,
        out_dir=out_dir,
        protocol=protocol,
        overwrite=overwrite,
        episode_timeout_s=episode_timeout_s,
        max_retries=max_retries,
        on_error=on_error,
        video_episodes=[("calvin", int(i)) for i in video_episodes],
        progress=progress,
    )
    summary = aggregate_calvin(records)
    if out_dir is not None:
        write_results(out_dir, protocol, summary, records, calvin_markdown(summary))
    return {**summary, "episodes": records}
