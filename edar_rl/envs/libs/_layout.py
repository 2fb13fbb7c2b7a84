"""The observation layout every simulator wrapper emits, built in one place.

Each wrapper (Meta-World, LIBERO, CALVIN) reads its simulator differently but
writes the same entries under the keys it was given (see :mod:`edar_rl.keys`):
proprio state, full simulator state, latched success, the episode index, the
instruction and, when the wrapper renders, the stacked views.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict

__all__ = ["blank_views", "current_views", "layout_observation"]


def blank_views(num_views: int, size: int) -> torch.Tensor:
    """All-zero uint8 views ``[M, 3, S, S]`` for steps whose pixels are switched off."""
    # numpy's calloc: torch.zeros fills in parallel and stalls on a busy 2-core machine
    return torch.from_numpy(np.zeros((num_views, 3, size, size), np.uint8))


def current_views(env) -> torch.Tensor:
    """The rendered views, or blank ones while ``env.render_images`` is off."""
    if env.render_images:
        return env.render_views()
    return blank_views(len(env.camera_names), env.image_size)


def layout_observation(
    env, *, state: torch.Tensor, sim_state: torch.Tensor, success: bool, images: torch.Tensor | None = None
) -> TensorDict:
    """One observation of ``env`` in the shared layout, on ``env.device``."""
    out = TensorDict(
        {
            env.state_key: state,
            env.sim_state_key: sim_state,
            env.success_key: torch.tensor([bool(success)]),
            env.episode_index_key: torch.tensor([env._current_episode_index]),
        },
        batch_size=(),
    )
    if images is not None:
        out.set(env.image_key, images)
    out.set_non_tensor(env.instruction_key, env.instruction)
    return out.to(env.device) if env.device is not None else out
