"""Rectified-flow (flow-matching) primitives, stateless and written once.

**Time convention** (the paper's, Downstream Policy section, used everywhere in
edar_rl): ``tau = 0`` is the noise endpoint ``Z_0 ~ N(0, I)`` and ``tau = 1`` the
data endpoint ``Z_1``. The probability path is the straight line

.. math::

    Z_\\tau = (1 - \\tau) Z_0 + \\tau Z_1, \\qquad
    \\frac{dZ_\\tau}{d\\tau} = Z_1 - Z_0,

so the regression target of the velocity field is ``Z_1 - Z_0`` and sampling
integrates ``dZ/dtau = v(Z, tau)`` forward from ``tau = 0`` to ``tau = 1``.
(LeRobot's pi0 uses the opposite convention, ``tau = 1`` noise; this module does
not.) Every function here is pure: no module state, no RNG state beyond the
optional ``generator``.

Examples:
    >>> import torch
    >>> z0 = torch.zeros(2, 4, 3)
    >>> z1 = torch.ones(2, 4, 3)
    >>> tau = torch.full((2,), 0.25)
    >>> interpolate(z0, z1, tau)[0, 0, 0].item()
    0.25
    >>> euler_integrate(lambda z, t: target_velocity(z0, z1), z0, steps=10).allclose(z1)
    True
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import torch

__all__ = ["TIME_SAMPLINGS", "TimeSampling", "sample_time", "interpolate", "target_velocity", "euler_integrate"]

VelocityFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


TimeSampling = Literal["uniform", "beta"]
TIME_SAMPLINGS: tuple[str, ...] = ("uniform", "beta")

#: pi0's time distribution (Black et al., 2024, Sec. "Flow matching"): ``(s - tau) / s ~ Beta(1.5, 1)``
#: in our convention (``tau = 0`` is noise), so noisier times are drawn more often; ``s = 0.999``
#: keeps ``tau`` off the data endpoint.
_BETA_ALPHA = 1.5
_BETA_CUTOFF = 0.999


def sample_time(
    batch_size: int,
    *,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
    generator: torch.Generator | None = None,
    distribution: TimeSampling = "uniform",
) -> torch.Tensor:
    """Draws one interpolation time per sample.

    Args:
        batch_size: number of samples ``B``.
        device: device of the result.
        dtype: floating dtype of the result.
        generator: optional RNG for reproducible draws.
        distribution: ``"uniform"`` (``tau ~ U[0, 1)``, the rectified-flow default and the paper's) or
            ``"beta"`` (pi0's: ``tau = s * (1 - u)``, ``u ~ Beta(1.5, 1)``, ``s = 0.999``, which weights
            the noisy end; drawn by inverting the CDF ``u^1.5``, so ``generator`` is honoured).

    Returns:
        ``tau`` of shape ``(B,)``.
    """
    if distribution not in TIME_SAMPLINGS:
        raise ValueError(f"distribution must be one of {TIME_SAMPLINGS}, got {distribution!r}.")
    u = torch.rand(batch_size, device=device, dtype=dtype, generator=generator)
    if distribution == "uniform":
        return u
    return _BETA_CUTOFF * (1.0 - u.pow(1.0 / _BETA_ALPHA))


def _expand_time(tau: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    # tau is per-sample (B,) or a scalar; broadcast it over the token dims of ``like``.
    if tau.ndim == 0:
        return tau
    return tau.reshape(*tau.shape, *([1] * (like.ndim - tau.ndim)))


def interpolate(z0: torch.Tensor, z1: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
    """Point of the straight path at time ``tau``: ``(1 - tau) * z0 + tau * z1``.

    Args:
        z0: noise endpoint ``(B, ...)``.
        z1: data endpoint, same shape as ``z0``.
        tau: times ``(B,)`` (or a scalar), broadcast over the trailing dims.

    Returns:
        ``Z_tau`` with the shape of ``z0``.
    """
    t = _expand_time(tau, z0)
    return (1.0 - t) * z0 + t * z1


def target_velocity(z0: torch.Tensor, z1: torch.Tensor) -> torch.Tensor:
    """Velocity of the straight path, constant in ``tau``: ``z1 - z0``.

    Args:
        z0: noise endpoint.
        z1: data endpoint.

    Returns:
        ``z1 - z0``.
    """
    return z1 - z0


def euler_integrate(velocity_fn: VelocityFn, z0: torch.Tensor, steps: int = 10) -> torch.Tensor:
    """Integrates ``dz/dtau = velocity_fn(z, tau)`` from ``tau = 0`` to ``tau = 1`` with explicit Euler.

    Uses ``steps`` uniform steps of size ``1 / steps``, evaluating the field at the
    left end of each step: ``z_{k+1} = z_k + v(z_k, k / steps) / steps``. A field
    that does not depend on ``z`` nor ``tau`` is therefore integrated exactly.

    Args:
        velocity_fn: ``(z, tau) -> v`` with ``z`` shaped like ``z0`` and ``tau`` of shape ``(B,)``.
        z0: start point at ``tau = 0``, ``(B, ...)``.
        steps: number of Euler steps (>= 1).

    Returns:
        ``z`` at ``tau = 1``, shaped like ``z0``.

    Raises:
        ValueError: if ``steps < 1``.
    """
    if steps < 1:
        raise ValueError(f"euler_integrate needs steps >= 1, got {steps}.")
    dt = 1.0 / steps
    z = z0
    batch = z0.shape[0] if z0.ndim else 1
    for k in range(steps):
        tau = torch.full((batch,), k * dt, device=z0.device, dtype=z0.dtype)
        z = z + dt * velocity_fn(z, tau)
    return z
