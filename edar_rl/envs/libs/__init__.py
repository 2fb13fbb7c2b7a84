"""Simulator wrappers that all emit the edar_rl layout (see :mod:`edar_rl.keys`).

Optional simulators are imported lazily: importing this package needs none of them; building
an env without its simulator raises an ``ImportError`` with the install line.
"""

from __future__ import annotations

from edar_rl.envs.libs.calvin import CALVIN_INSTRUCTIONS, CalvinEnv, CalvinWrapper, convert_calvin_action
from edar_rl.envs.libs.libero import LIBERO_MAX_STEPS, LIBERO_SUITES, LiberoEnv, make_libero_env
from edar_rl.envs.libs.metaworld import (
    DEFAULT_CAMERAS,
    MetaWorldEnv,
    MetaWorldWrapper,
    make_metaworld_env,
    metaworld_goals,
)
from edar_rl.envs.libs.metaworld_experts import MetaWorldExpertPolicy, run_expert_episode, scripted_expert
from edar_rl.envs.libs.metaworld_tasks import (
    DIFFICULTY_GROUPS,
    MT10_TASKS,
    MT50_TASKS,
    TASK_INSTRUCTIONS,
    resolve_tasks,
    task_difficulty,
    task_instruction,
)

__all__ = [
    "MetaWorldWrapper",
    "MetaWorldEnv",
    "MetaWorldExpertPolicy",
    "make_metaworld_env",
    "metaworld_goals",
    "run_expert_episode",
    "scripted_expert",
    "DEFAULT_CAMERAS",
    "MT10_TASKS",
    "MT50_TASKS",
    "DIFFICULTY_GROUPS",
    "TASK_INSTRUCTIONS",
    "resolve_tasks",
    "task_difficulty",
    "task_instruction",
    "LiberoEnv",
    "make_libero_env",
    "LIBERO_SUITES",
    "LIBERO_MAX_STEPS",
    "CalvinWrapper",
    "CalvinEnv",
    "CALVIN_INSTRUCTIONS",
    "convert_calvin_action",
]
