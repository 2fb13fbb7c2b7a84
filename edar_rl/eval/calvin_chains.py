"""The official CALVIN evaluation chains: 1000 chains of 5 instructions and their initial scenes.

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

:mod:`edar_rl.eval.calvin` runs the chains under the official protocol.

Examples:
    >>> from edar_rl.eval.calvin_chains import get_sequences
    >>> state, chain = get_sequences(1000)[0]
    >>> chain
    ('rotate_blue_block_right', 'move_slider_right', 'lift_red_block_slider', 'place_in_slider', 'turn_off_lightbulb')
"""

from __future__ import annotations

import base64
import functools
import itertools
import json
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from edar_rl.errors import missing_key_error

__all__ = [
    "TASK_CATEGORIES",
    "TASK_TRANSITIONS",
    "STATE_VARIABLES",
    "NUM_SEQUENCES",
    "CHAIN_LEN",
    "fnv1_32",
    "initial_states",
    "check_sequence",
    "get_sequences",
    "generate_sequences",
    "encode_chains",
    "decode_chains",
    "initial_condition_to_obs",
]

#: Chains in the official evaluation.
NUM_SEQUENCES = 1000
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
    produced (``edar_rl/eval/_calvin_chain_table.py``; a slow test regenerates and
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
        from edar_rl.eval._calvin_chain_table import OFFICIAL_CHAINS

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
        raise missing_key_error(f"Initial state lacks {missing}", state)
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
