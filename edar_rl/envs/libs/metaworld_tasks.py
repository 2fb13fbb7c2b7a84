"""Meta-World v3 task lists, difficulty groups and English instructions, in one place.

Sources:

* **MT10 / MT50** are the benchmark sets of Meta-World (Yu et al., 2019,
  https://arxiv.org/abs/1910.10897), taken from ``metaworld.env_dict`` of the installed
  ``metaworld==3.1.1`` so that the order matches the library's own ``MT10_V3``/``MT50_V3``.
* **Difficulty groups** (easy 28, medium 11, hard 6, very hard 5) are the grouping of
  Seo et al., 2022, *Masked World Models for Visual Control*, Appendix
  (https://arxiv.org/abs/2206.14244), which itself follows the success-rate split of
  Seo et al., *Reinforcement Learning with Action-Free Pre-Training from Videos* (2022).
  The same lists are used by TinyVLA and SmolVLA (LeRobot's Meta-World evaluation), and
  by the EDAR paper (Table "Comparison on Meta-World"); we only renamed ``-v2`` to ``-v3``.
* **Instructions** are short imperative English paraphrases of the official task
  descriptions (https://metaworld.farama.org/benchmark/task_descriptions/), written once
  here so that datasets, policies and evaluation all read the same string.

Examples:
    >>> from edar_rl.envs.libs.metaworld_tasks import resolve_tasks, DIFFICULTY_GROUPS
    >>> len(resolve_tasks("MT50")), [len(DIFFICULTY_GROUPS[k]) for k in DIFFICULTY_GROUPS]
    (50, [28, 11, 6, 5])
    >>> resolve_tasks("reach-v3")
    ('reach-v3',)
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

__all__ = [
    "MT10_TASKS",
    "MT50_TASKS",
    "EASY_TASKS",
    "MEDIUM_TASKS",
    "HARD_TASKS",
    "VERY_HARD_TASKS",
    "DIFFICULTY_GROUPS",
    "TASK_INSTRUCTIONS",
    "TASK_SETS",
    "Difficulty",
    "resolve_tasks",
    "task_difficulty",
    "task_instruction",
    "check_task",
]

#: MT10, in ``metaworld.env_dict.MT10_V3`` order.
MT10_TASKS: tuple[str, ...] = (
    "reach-v3",
    "push-v3",
    "pick-place-v3",
    "door-open-v3",
    "drawer-open-v3",
    "drawer-close-v3",
    "button-press-topdown-v3",
    "peg-insert-side-v3",
    "window-open-v3",
    "window-close-v3",
)

#: MT50, in ``metaworld.env_dict.MT50_V3`` order (alphabetical).
MT50_TASKS: tuple[str, ...] = (
    "assembly-v3",
    "basketball-v3",
    "bin-picking-v3",
    "box-close-v3",
    "button-press-topdown-v3",
    "button-press-topdown-wall-v3",
    "button-press-v3",
    "button-press-wall-v3",
    "coffee-button-v3",
    "coffee-pull-v3",
    "coffee-push-v3",
    "dial-turn-v3",
    "disassemble-v3",
    "door-close-v3",
    "door-lock-v3",
    "door-open-v3",
    "door-unlock-v3",
    "hand-insert-v3",
    "drawer-close-v3",
    "drawer-open-v3",
    "faucet-open-v3",
    "faucet-close-v3",
    "hammer-v3",
    "handle-press-side-v3",
    "handle-press-v3",
    "handle-pull-side-v3",
    "handle-pull-v3",
    "lever-pull-v3",
    "pick-place-wall-v3",
    "pick-out-of-hole-v3",
    "pick-place-v3",
    "plate-slide-v3",
    "plate-slide-side-v3",
    "plate-slide-back-v3",
    "plate-slide-back-side-v3",
    "peg-insert-side-v3",
    "peg-unplug-side-v3",
    "soccer-v3",
    "stick-push-v3",
    "stick-pull-v3",
    "push-v3",
    "push-wall-v3",
    "push-back-v3",
    "reach-v3",
    "reach-wall-v3",
    "shelf-place-v3",
    "sweep-into-v3",
    "sweep-v3",
    "window-open-v3",
    "window-close-v3",
)

#: Seo et al. (2022) "easy" group: 28 tasks.
EASY_TASKS: tuple[str, ...] = (
    "button-press-v3",
    "button-press-topdown-v3",
    "button-press-topdown-wall-v3",
    "button-press-wall-v3",
    "coffee-button-v3",
    "dial-turn-v3",
    "door-close-v3",
    "door-lock-v3",
    "door-open-v3",
    "door-unlock-v3",
    "drawer-close-v3",
    "drawer-open-v3",
    "faucet-close-v3",
    "faucet-open-v3",
    "handle-press-v3",
    "handle-press-side-v3",
    "handle-pull-v3",
    "handle-pull-side-v3",
    "lever-pull-v3",
    "plate-slide-v3",
    "plate-slide-back-v3",
    "plate-slide-back-side-v3",
    "plate-slide-side-v3",
    "reach-v3",
    "reach-wall-v3",
    "window-close-v3",
    "window-open-v3",
    "peg-unplug-side-v3",
)

#: Seo et al. (2022) "medium" group: 11 tasks.
MEDIUM_TASKS: tuple[str, ...] = (
    "basketball-v3",
    "bin-picking-v3",
    "box-close-v3",
    "coffee-pull-v3",
    "coffee-push-v3",
    "hammer-v3",
    "peg-insert-side-v3",
    "push-wall-v3",
    "soccer-v3",
    "sweep-v3",
    "sweep-into-v3",
)

#: Seo et al. (2022) "hard" group: 6 tasks.
HARD_TASKS: tuple[str, ...] = (
    "assembly-v3",
    "hand-insert-v3",
    "pick-out-of-hole-v3",
    "pick-place-v3",
    "push-v3",
    "push-back-v3",
)

#: Seo et al. (2022) "very hard" group: 5 tasks.
VERY_HARD_TASKS: tuple[str, ...] = (
    "shelf-place-v3",
    "disassemble-v3",
    "stick-pull-v3",
    "stick-push-v3",
    "pick-place-wall-v3",
)

Difficulty = Literal["easy", "medium", "hard", "very_hard"]

#: The four groups, in the order the paper's table reports them.
DIFFICULTY_GROUPS: dict[str, tuple[str, ...]] = {
    "easy": EASY_TASKS,
    "medium": MEDIUM_TASKS,
    "hard": HARD_TASKS,
    "very_hard": VERY_HARD_TASKS,
}

#: Named task sets accepted by :func:`resolve_tasks` (case-insensitive).
TASK_SETS: dict[str, tuple[str, ...]] = {
    "mt10": MT10_TASKS,
    "mt50": MT50_TASKS,
    **DIFFICULTY_GROUPS,
}

#: One English instruction per task (paraphrases of the official task descriptions).
TASK_INSTRUCTIONS: dict[str, str] = {
    "assembly-v3": "pick up the nut and place it onto the peg",
    "basketball-v3": "pick up the basketball and dunk it into the basket",
    "bin-picking-v3": "pick up the puck from one bin and place it into the other bin",
    "box-close-v3": "pick up the box lid and place it onto the box",
    "button-press-topdown-v3": "press the button from the top",
    "button-press-topdown-wall-v3": "bypass the wall and press the button from the top",
    "button-press-v3": "press the button",
    "button-press-wall-v3": "bypass the wall and press the button",
    "coffee-button-v3": "push the button on the coffee machine",
    "coffee-pull-v3": "pull the mug away from the coffee machine",
    "coffee-push-v3": "push the mug under the coffee machine",
    "dial-turn-v3": "rotate the dial 180 degrees",
    "disassemble-v3": "pick the nut off the peg",
    "door-close-v3": "close the door",
    "door-lock-v3": "lock the door by rotating the lock clockwise",
    "door-open-v3": "open the door",
    "door-unlock-v3": "unlock the door by rotating the lock counter-clockwise",
    "hand-insert-v3": "insert the gripper into the hole",
    "drawer-close-v3": "push the drawer closed",
    "drawer-open-v3": "pull the drawer open",
    "faucet-open-v3": "rotate the faucet counter-clockwise",
    "faucet-close-v3": "rotate the faucet clockwise",
    "hammer-v3": "hammer the screw into the wall",
    "handle-press-side-v3": "press the handle down sideways",
    "handle-press-v3": "press the handle down",
    "handle-pull-side-v3": "pull the handle up sideways",
    "handle-pull-v3": "pull the handle up",
    "lever-pull-v3": "pull the lever down 90 degrees",
    "pick-place-wall-v3": "pick up the puck, bypass the wall and place the puck at the goal",
    "pick-out-of-hole-v3": "pick the puck up out of the hole",
    "pick-place-v3": "pick up the puck and place it at the goal",
    "plate-slide-v3": "slide the plate into the cabinet",
    "plate-slide-side-v3": "slide the plate into the cabinet sideways",
    "plate-slide-back-v3": "slide the plate out of the cabinet",
    "plate-slide-back-side-v3": "slide the plate out of the cabinet sideways",
    "peg-insert-side-v3": "insert the peg into the hole sideways",
    "peg-unplug-side-v3": "unplug the peg sideways",
    "soccer-v3": "kick the soccer ball into the goal",
    "stick-push-v3": "grasp the stick and push the box with it",
    "stick-pull-v3": "grasp the stick and pull the box with it",
    "push-v3": "push the puck to the goal",
    "push-wall-v3": "bypass the wall and push the puck to the goal",
    "push-back-v3": "pull the puck back to the goal",
    "reach-v3": "reach the goal position",
    "reach-wall-v3": "bypass the wall and reach the goal position",
    "shelf-place-v3": "pick up the puck and place it onto the shelf",
    "sweep-into-v3": "sweep the puck into the hole",
    "sweep-v3": "sweep the puck off the table",
    "window-open-v3": "push the window open",
    "window-close-v3": "push the window closed",
}


def check_task(task: str) -> str:
    """Return ``task`` if it is an MT50 task name, else raise a helpful error.

    Args:
        task: a Meta-World v3 task name such as ``"reach-v3"``.

    Returns:
        The same name.

    Raises:
        ValueError: the name is not one of the 50 v3 tasks (the message lists them).
    """
    if task not in TASK_INSTRUCTIONS:
        import difflib

        from edar_rl.errors import UserValueError

        if task.endswith("-v2") and task[:-3] + "-v3" in TASK_INSTRUCTIONS:
            guess = f"Did you mean {task[:-3] + '-v3'!r}? Only v3 tasks exist in metaworld 3.x. "
        else:
            close = difflib.get_close_matches(task, [*TASK_INSTRUCTIONS, *TASK_SETS], n=3)
            guess = f"Did you mean {' or '.join(map(repr, close))}? " if close else ""
        raise UserValueError(
            f"Unknown Meta-World task {task!r}",
            hint=f"{guess}Valid task names: {sorted(TASK_INSTRUCTIONS)}; valid task sets: {sorted(TASK_SETS)}.",
        )
    return task


def resolve_tasks(tasks: str | Sequence[str]) -> tuple[str, ...]:
    """Expand a task set name (``"MT10"``, ``"MT50"``, ``"easy"``, ...) or task names.

    Args:
        tasks: a set name from :data:`TASK_SETS` (case-insensitive), a single task name,
            or a sequence mixing both.

    Returns:
        The task names, in order, duplicates removed.

    Raises:
        ValueError: an entry is neither a set name nor a task name.
    """
    items = [tasks] if isinstance(tasks, str) else list(tasks)
    out: list[str] = []
    for item in items:
        # "MT10", "very-hard", "Very_Hard" all name a set; task names never collide with them
        expanded = TASK_SETS.get(item.lower().replace("-", "_"))
        names = expanded if expanded is not None else (check_task(item),)
        for name in names:
            if name not in out:
                out.append(name)
    return tuple(out)


def task_difficulty(task: str) -> str:
    """Difficulty group (``"easy"``, ``"medium"``, ``"hard"``, ``"very_hard"``) of a task."""
    check_task(task)
    for group, names in DIFFICULTY_GROUPS.items():
        if task in names:
            return group
    raise AssertionError(f"{task} is in MT50 but in no difficulty group")  # pinned by tests


def task_instruction(task: str) -> str:
    """The English instruction of a task."""
    return TASK_INSTRUCTIONS[check_task(task)]
