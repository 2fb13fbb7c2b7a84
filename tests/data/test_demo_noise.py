"""Teleoperation-style perturbations of a scripted expert (no simulator: the process alone)."""

from __future__ import annotations

import pytest
import torch

from edar_rl.data.demo_noise import TeleopNoise
from edar_rl.errors import UserValueError


def _stream(noise: TeleopNoise, steps: int, seed: int = 0, action: torch.Tensor | None = None) -> torch.Tensor:
    state = noise.start(torch.Generator().manual_seed(seed))
    a = torch.zeros(4) if action is None else action
    return torch.stack([state(a) for _ in range(steps)])


class TestTeleopNoise:
    def test_scale_zero_is_the_clean_expert(self):
        a = torch.tensor([0.3, -0.2, 0.9, 1.0])
        torch.testing.assert_close(_stream(TeleopNoise(scale=0.0), 50, action=a), a.expand(50, 4))

    def test_seeded_reproducible_and_seed_dependent(self):
        nz = TeleopNoise(scale=1.0)
        torch.testing.assert_close(_stream(nz, 300, seed=3), _stream(nz, 300, seed=3), rtol=0, atol=0)
        assert not torch.equal(_stream(nz, 300, seed=3), _stream(nz, 300, seed=4))

    def test_drift_is_temporally_correlated_with_the_set_std(self):
        nz = TeleopNoise(scale=0.5, noise_std=0.2, correlation=0.9, pause_rate=0.0, detour_rate=0.0)
        x = _stream(nz, 20000)[:, :3]
        std = x.std(0)
        assert torch.allclose(std, torch.full((3,), 0.1), rtol=0.15), std  # noise_std * scale
        lag1 = torch.corrcoef(torch.stack([x[:-1, 0], x[1:, 0]]))[0, 1]
        assert abs(float(lag1) - 0.9) < 0.03, lag1
        # white noise would have no lag-1 correlation: the check above can fail
        white = _stream(TeleopNoise(scale=0.5, correlation=0.0, pause_rate=0.0, detour_rate=0.0), 5000)[:, 0]
        assert abs(float(torch.corrcoef(torch.stack([white[:-1], white[1:]]))[0, 1])) < 0.05

    def test_pauses_stop_translation_for_bounded_runs_and_keep_the_gripper(self):
        nz = TeleopNoise(scale=1.0, pause_rate=0.05, pause_steps=(4, 6), detour_rate=0.0)
        a = torch.tensor([0.5, 0.5, 0.5, -1.0])
        out = _stream(nz, 4000, action=a)
        paused = (out[:, :3] == 0).all(-1)
        assert paused.any() and (out[:, 3] == -1.0).all()
        runs, n = [], 0
        for p in paused.tolist():
            if p:
                n += 1
            elif n:
                runs.append(n)
                n = 0
        # a pause lasts 4-6 steps; one may start the step after another ends (a longer run)
        assert min(runs) >= 4
        assert sum(1 for r in runs if 4 <= r <= 6) > 0.8 * len(runs)
        assert 0.1 < float(paused.float().mean()) < 0.35  # ~ rate * mean length / (1 + rate * mean length)

    def test_detours_push_with_the_set_speed_then_end(self):
        nz = TeleopNoise(scale=0.5, noise_std=0.0, pause_rate=0.0, detour_rate=0.02, detour_steps=(7, 7),
                         detour_speed=0.8)
        out = _stream(nz, 3000)
        push = out[:, :3].norm(dim=-1)
        on = push > 0
        assert on.any() and not on.all()
        torch.testing.assert_close(push[on], torch.full_like(push[on], 0.4))  # detour_speed * scale
        first = int(on.nonzero()[0])
        assert on[first:first + 7].all() and not on[first + 7]  # exactly detour_steps long
        # the push keeps one direction during a detour
        d = out[first:first + 7, :3]
        torch.testing.assert_close(d, d[:1].expand_as(d))

    def test_clipped_to_the_action_box_and_batched_rows_independent(self):
        out = _stream(TeleopNoise(scale=3.0, pause_rate=0.0, detour_rate=0.0), 500,
                      action=torch.tensor([1.0, -1.0, 1.0, 1.0]))
        assert out.abs().max() <= 1.0
        state = TeleopNoise(scale=1.0).start(torch.Generator().manual_seed(0))
        rows = torch.stack([state(torch.zeros(2, 4)) for _ in range(200)])  # [T, 2, 4]
        assert not torch.equal(rows[:, 0], rows[:, 1])
        with pytest.raises(ValueError, match="batch of 2"):
            state(torch.zeros(3, 4))

    @pytest.mark.parametrize("kwargs, match", [
        (dict(scale=-0.1), "scale must be >= 0"),
        (dict(scale=1.0, correlation=1.0), "correlation"),
        (dict(scale=1.0, pause_steps=(5, 2)), "pause_steps"),
        (dict(scale=200.0), "probabilities per step"),
    ])
    def test_bad_values_say_what_to_do(self, kwargs, match):
        with pytest.raises(UserValueError, match=match):
            TeleopNoise(**kwargs)

    def test_translation_dims_required(self):
        state = TeleopNoise(scale=1.0).start()
        with pytest.raises(UserValueError, match="first 3 action coordinates"):
            state(torch.zeros(2))
