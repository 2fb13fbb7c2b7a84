"""The flow-matching primitives, pinned exactly (time convention: tau=0 noise, tau=1 data)."""

from __future__ import annotations

import math

import pytest
import torch

from edar_rl.policies.flow_matching import euler_integrate, interpolate, sample_time, target_velocity


class TestInterpolate:
    def test_endpoints_follow_the_paper_convention(self):
        z0, z1 = torch.randn(3, 4, 2), torch.randn(3, 4, 2)
        assert torch.equal(interpolate(z0, z1, torch.zeros(3)), z0)  # tau=0 is noise
        assert torch.equal(interpolate(z0, z1, torch.ones(3)), z1)  # tau=1 is data

    def test_per_sample_time_against_naive_loop(self):
        z0, z1, tau = torch.randn(5, 4, 3), torch.randn(5, 4, 3), torch.rand(5)
        out = interpolate(z0, z1, tau)
        for i in range(5):
            ref = (1 - tau[i]) * z0[i] + tau[i] * z1[i]
            torch.testing.assert_close(out[i], ref)

    def test_path_derivative_is_the_target_velocity(self):
        z0, z1 = torch.randn(2, 3), torch.randn(2, 3)
        tau, h = torch.full((2,), 0.3), 1e-3
        fd = (interpolate(z0, z1, tau + h) - interpolate(z0, z1, tau)) / h
        torch.testing.assert_close(fd, target_velocity(z0, z1), atol=1e-3, rtol=1e-3)
        assert torch.equal(target_velocity(z0, z1), z1 - z0)


class TestEulerIntegrate:
    @pytest.mark.parametrize("steps", [1, 3, 10])
    def test_constant_field_is_integrated_exactly(self, steps):
        z0, c = torch.randn(4, 2, 3), torch.randn(4, 2, 3)
        out = euler_integrate(lambda z, t: c, z0, steps=steps)
        torch.testing.assert_close(out, z0 + c, atol=1e-6, rtol=0)

    @pytest.mark.parametrize("steps", [1, 4, 10])
    def test_linear_field_matches_the_euler_closed_form(self, steps):
        # dz/dtau = a z: Euler gives z0 (1 + a/n)^n exactly; the ODE's solution is z0 e^a.
        a, z0 = -0.7, torch.randn(2, 5, dtype=torch.float64)
        out = euler_integrate(lambda z, t: a * z, z0, steps=steps)
        torch.testing.assert_close(out, z0 * (1 + a / steps) ** steps)

    def test_linear_field_converges_to_the_ode_solution(self):
        a, z0 = 0.5, torch.ones(1, 1, dtype=torch.float64)
        err = [abs(euler_integrate(lambda z, t: a * z, z0, steps=n).item() - math.exp(a)) for n in (10, 100, 1000)]
        assert err[0] > err[1] > err[2] and err[2] < 1e-3

    def test_time_grid_is_left_endpoints_from_zero(self):
        # dz/dtau = tau: left-endpoint Euler sums k/n * 1/n = (n - 1) / (2n).
        seen = []

        def field(z, tau):
            seen.append(tau.clone())
            return tau[:, None].expand_as(z)

        out = euler_integrate(field, torch.zeros(2, 1, dtype=torch.float64), steps=4)
        torch.testing.assert_close(out, torch.full((2, 1), 3 / 8, dtype=torch.float64))
        assert [t[0].item() for t in seen] == [0.0, 0.25, 0.5, 0.75]
        assert all(t.shape == (2,) for t in seen)

    def test_rejects_zero_steps(self):
        with pytest.raises(ValueError, match="steps >= 1"):
            euler_integrate(lambda z, t: z, torch.zeros(1, 1), steps=0)


def test_sample_time_is_uniform_on_unit_interval():
    g = torch.Generator().manual_seed(0)
    tau = sample_time(20_000, generator=g)
    assert tau.shape == (20_000,) and tau.min() >= 0 and tau.max() < 1
    assert abs(tau.mean().item() - 0.5) < 0.01
    assert torch.equal(sample_time(5, generator=torch.Generator().manual_seed(1)),
                       sample_time(5, generator=torch.Generator().manual_seed(1)))


def test_beta_time_sampling_follows_pi0s_law():
    # (s - tau) / s ~ Beta(1.5, 1): P(tau <= t) = 1 - (1 - t / s) ** 1.5, against the empirical CDF
    g = torch.Generator().manual_seed(0)
    tau = sample_time(50_000, generator=g, distribution="beta")
    assert tau.min() >= 0 and tau.max() <= 0.999
    for t in (0.1, 0.3, 0.5, 0.9):
        expected = 1 - (1 - t / 0.999) ** 1.5
        assert abs((tau <= t).float().mean().item() - expected) < 0.01
    assert abs(tau.mean().item() - 0.999 * 0.4) < 0.01  # E[u] = 1.5 / 2.5
    with pytest.raises(ValueError, match="distribution must be one of"):
        sample_time(2, distribution="logit_normal")
