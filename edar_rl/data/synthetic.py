"""A synthetic dataset in the edar_rl format, for tests, benchmarks and toy recipe configs.

Every frame encodes its own dataset row, so a sampled batch can be checked against a naive
reference: ``action[..., 0]`` is the row, image channel 0 / 1 hold ``row % 256`` /
``row // 256 % 256`` on every pixel (channel 2 carries the view index), and ``sim_state[..., 0]``
is the row. The remaining entries are seeded Gaussian noise.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch
from tensordict import TensorDict

from edar_rl.data.format import DatasetWriter
from edar_rl.keys import ACTION_KEY, IMAGE_KEY, SIM_STATE_KEY, STATE_KEY, SUCCESS_KEY

__all__ = ["write_synthetic_dataset"]


def write_synthetic_dataset(
    out_dir: str | Path,
    *,
    episode_lengths: Sequence[int] = (20, 7, 33, 3, 16),
    num_tasks: int = 2,
    num_views: int = 2,
    image_size: int = 16,
    action_dim: int = 4,
    state_dim: int = 4,
    sim_state_dim: int = 39,
    with_images: bool = True,
    seed: int = 0,
    overwrite: bool = False,
) -> Path:
    """Write a dataset whose frames encode their row (see the module docstring).

    Args:
        out_dir: the dataset directory to create.
        episode_lengths: frames per episode; episode ``i`` belongs to task ``i % num_tasks``.
        num_tasks: number of tasks (instructions ``"synthetic task {k}"``).
        num_views: camera views per frame.
        image_size: square image side.
        action_dim / state_dim / sim_state_dim: feature sizes (``sim_state_dim=0``: none).
        with_images: store ``IMAGE_KEY`` frames.
        seed: seed of the noise.
        overwrite: replace an existing ``out_dir``.

    Returns:
        ``out_dir``.

    Examples:
        >>> path = write_synthetic_dataset(tmp_path / "toy", episode_lengths=[10, 5])  # doctest: +SKIP
    """
    g = torch.Generator().manual_seed(seed)
    writer = DatasetWriter(out_dir, overwrite=overwrite)
    row = 0
    for i, length in enumerate(episode_lengths):
        rows = torch.arange(row, row + length)
        action = torch.randn(length, action_dim, generator=g)
        action[:, 0] = rows.float()
        td = TensorDict(
            {
                ACTION_KEY: action,
                STATE_KEY: torch.randn(length, state_dim, generator=g),
                SUCCESS_KEY: (torch.arange(length) == length - 1).unsqueeze(-1),
            },
            batch_size=[length],
        )
        if sim_state_dim:
            sim = torch.randn(length, sim_state_dim, generator=g)
            sim[:, 0] = rows.float()
            td.set(SIM_STATE_KEY, sim)
        if with_images:
            img = torch.zeros(length, num_views, 3, image_size, image_size, dtype=torch.uint8)
            img[:, :, 0] = (rows % 256).to(torch.uint8).view(-1, 1, 1, 1)
            img[:, :, 1] = (rows // 256 % 256).to(torch.uint8).view(-1, 1, 1, 1)
            img[:, :, 2] = torch.arange(num_views, dtype=torch.uint8).view(1, -1, 1, 1)
            td.set(IMAGE_KEY, img)
        writer.add_episode(td, task_id=i % num_tasks, success=True)
        row += length
    return writer.close(
        tasks=[f"task-{k}" for k in range(num_tasks)],
        instructions=[f"synthetic task {k}" for k in range(num_tasks)],
        views=[f"view{v}" for v in range(num_views)] if with_images else [],
        fps=10.0,
        source="synthetic",
        collection={"episode_lengths": list(episode_lengths), "seed": seed},
    )
