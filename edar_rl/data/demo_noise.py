"""Teleoperation-style perturbations of a scripted expert: a stand-in for human demonstrations.

The paper trains on teleoperated data; our scripted experts are perfectly smooth and never hesitate.
:class:`TeleopNoise` turns an expert's action stream into a sloppier one with the three things that
distinguish a human operator's stream, each seeded and each scaled by one number, ``scale``:

- **temporally correlated noise** on the translation command: an AR(1) (discretised
  Ornstein-Uhlenbeck) process with stationary std ``noise_std * scale`` and per-step correlation
  ``correlation`` (0.9: a time constant of 10 steps = 0.125 s at Meta-World's 80 Hz), so the arm
  wanders instead of jittering;
- **pauses**: with probability ``pause_rate * scale`` per step the operator stops translating for
  ``pause_steps`` steps (the gripper command stays the expert's);
- **corrective detours**: with probability ``detour_rate * scale`` per step a constant push of norm
  ``detour_speed * scale`` in a uniformly random direction is added for ``detour_steps`` steps; the
  expert is closed-loop, so it corrects the detour afterwards.

Only the first three action coordinates (the end-effector translation) are perturbed; the gripper
channel is left to the expert (a noisy gripper mostly drops objects, which the success filter then
discards). The result is clipped to ``[-1, 1]``. ``scale = 0`` returns the expert's actions unchanged.

Used by :class:`~edar_rl.envs.libs.metaworld_experts.MetaWorldExpertPolicy` (``teleop_noise=``) and
:func:`~edar_rl.data.collect.collect_metaworld_demos` (``teleop_noise_scale=``), which keeps only the
successful episodes.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from edar_rl.errors import UserValueError

__all__ = ["TeleopNoise", "TeleopNoiseState"]

#: how many leading action coordinates are the translation command (Meta-World: dx, dy, dz, gripper)
TRANSLATION_DIMS = 3


@dataclass(frozen=True)
class TeleopNoise:
    """The perturbation's parameters (the collector stores ``scale`` in a dataset's ``meta.json``; the rest are
    these defaults there).

    Args:
        scale: the one knob: multiplies the noise std, the pause and detour rates and the detour
            speed. ``0``: clean expert; ``1``: the defaults below.
        noise_std: stationary std of the correlated translation noise at ``scale = 1`` (action units;
            Meta-World moves the hand up to 1 cm per unit per step).
        correlation: AR(1) coefficient per step, in ``[0, 1)``.
        pause_rate: probability per step of starting a pause at ``scale = 1``.
        pause_steps: ``(min, max)`` length of a pause, in steps (inclusive).
        detour_rate: probability per step of starting a detour at ``scale = 1``.
        detour_steps: ``(min, max)`` length of a detour, in steps (inclusive).
        detour_speed: norm of the detour's translation push at ``scale = 1``.
    """

    scale: float = 0.0
    noise_std: float = 0.3
    correlation: float = 0.9
    pause_rate: float = 0.01
    pause_steps: tuple[int, int] = (5, 15)
    detour_rate: float = 0.01
    detour_steps: tuple[int, int] = (5, 12)
    detour_speed: float = 0.6

    def __post_init__(self):
        if self.scale < 0:
            raise UserValueError(f"teleop noise scale must be >= 0, got {self.scale}", hint="pass 0 for clean demos")
        if not 0.0 <= self.correlation < 1.0:
            raise UserValueError(f"correlation must be in [0, 1), got {self.correlation}",
                                 hint="0.9 gives a 10-step time constant")
        for name in ("pause_steps", "detour_steps"):
            lo, hi = getattr(self, name)
            if not 1 <= lo <= hi:
                raise UserValueError(f"{name} must be (min, max) with 1 <= min <= max, got {(lo, hi)}",
                                     hint="e.g. (5, 15)")
        if self.pause_rate * self.scale > 1 or self.detour_rate * self.scale > 1:
            raise UserValueError("pause_rate * scale and detour_rate * scale are probabilities per step and "
                                 f"must be <= 1 (got {self.pause_rate * self.scale}, {self.detour_rate * self.scale})",
                                 hint="lower the scale")

    @property
    def active(self) -> bool:
        return self.scale > 0

    def start(self, generator: torch.Generator | None = None) -> TeleopNoiseState:
        """A fresh per-episode state drawing from ``generator``."""
        return TeleopNoiseState(self, generator)


class TeleopNoiseState:
    """One episode's perturbation process: call it once per step with the expert's action(s).

    Works on an action ``[A]`` or a batch ``[B, A]`` (each row its own process; the batch size must
    not change within an episode). Every random number comes from ``generator``, so a seeded
    generator reproduces the episode exactly.
    """

    def __init__(self, noise: TeleopNoise, generator: torch.Generator | None = None):
        self.noise = noise
        self.generator = generator
        self._ar: torch.Tensor | None = None  # [B, 3] correlated noise
        self._pause_left: torch.Tensor | None = None  # [B] steps of the current pause still to run
        self._detour_left: torch.Tensor | None = None  # [B]
        self._detour_push: torch.Tensor | None = None  # [B, 3]

    def _rand(self, *shape: int) -> torch.Tensor:
        return torch.rand(shape, generator=self.generator, dtype=torch.float64)

    def _randn(self, *shape: int) -> torch.Tensor:
        return torch.randn(shape, generator=self.generator, dtype=torch.float64)

    def _lengths(self, bounds: tuple[int, int], n: int) -> torch.Tensor:
        lo, hi = bounds
        return torch.randint(lo, hi + 1, (n,), generator=self.generator)

    def __call__(self, action: torch.Tensor) -> torch.Tensor:
        nz = self.noise
        if not nz.active:
            return action
        if action.shape[-1] < TRANSLATION_DIMS:
            raise UserValueError(f"TeleopNoise perturbs the first {TRANSLATION_DIMS} action coordinates; got an "
                                 f"action of size {action.shape[-1]}", hint="use it with end-effector delta actions")
        flat = action.reshape(-1, action.shape[-1]).to(torch.float64)
        b = flat.shape[0]
        s = nz.scale
        if self._ar is None:
            self._ar = self._randn(b, TRANSLATION_DIMS) * nz.noise_std * s  # start at the stationary law
            self._pause_left = torch.zeros(b, dtype=torch.long)
            self._detour_left = torch.zeros(b, dtype=torch.long)
            self._detour_push = torch.zeros(b, TRANSLATION_DIMS, dtype=torch.float64)
        elif self._ar.shape[0] != b:
            raise ValueError(f"TeleopNoiseState started on a batch of {self._ar.shape[0]}, got {b}; "
                             "start a new state per episode.")
        rho = nz.correlation
        innov = self._randn(b, TRANSLATION_DIMS) * (nz.noise_std * s * (1.0 - rho**2) ** 0.5)
        self._ar = rho * self._ar + innov

        # events start only when none of the same kind is running (drawn every step: a fixed draw count)
        start_pause = (self._rand(b) < nz.pause_rate * s) & (self._pause_left == 0)
        pause_len = self._lengths(nz.pause_steps, b)
        start_detour = (self._rand(b) < nz.detour_rate * s) & (self._detour_left == 0)
        detour_len = self._lengths(nz.detour_steps, b)
        direction = self._randn(b, TRANSLATION_DIMS)
        direction = direction / direction.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        self._pause_left = torch.where(start_pause, pause_len, self._pause_left)
        self._detour_left = torch.where(start_detour, detour_len, self._detour_left)
        self._detour_push = torch.where(start_detour[:, None], direction * nz.detour_speed * s, self._detour_push)

        out = flat.clone()
        move = out[:, :TRANSLATION_DIMS] + self._ar
        move = move + torch.where((self._detour_left > 0)[:, None], self._detour_push, torch.zeros_like(move))
        move = torch.where((self._pause_left > 0)[:, None], torch.zeros_like(move), move)
        out[:, :TRANSLATION_DIMS] = move
        self._pause_left = (self._pause_left - 1).clamp_min(0)
        self._detour_left = (self._detour_left - 1).clamp_min(0)
        return out.clamp(-1.0, 1.0).to(action.dtype).reshape(action.shape)
