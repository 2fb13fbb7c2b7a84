"""FiniteObservationCheck: non-finite observations are named and never reach the policy."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import ObservationNorm, TransformedEnv

from edar_rl import keys as K
from edar_rl.envs.checks import FiniteObservationCheck, NonFiniteObservationError


class TestFiniteObservationCheck:
    def test_names_every_bad_entry(self):
        td = TensorDict({K.STATE_KEY: torch.tensor([0.0, float("nan")]),
                         K.SIM_STATE_KEY: torch.tensor([float("inf"), 1.0, float("-inf")]),
                         "fine": torch.ones(3)}, [])
        with pytest.raises(NonFiniteObservationError,
                           match=r"\('observation', 'state'\) \(1 of 2.*\('observation', 'sim_state'\) \(2 of 3"):
            FiniteObservationCheck()(td)

    def test_finite_and_integer_entries_pass(self):
        td = TensorDict({"a": torch.zeros(2), "b": torch.ones(2, dtype=torch.int64)}, [])
        assert FiniteObservationCheck()(td) is td

    @pytest.mark.metaworld
    def test_in_an_env_before_the_policy(self):
        from edar_rl.envs.libs.metaworld import MetaWorldEnv

        env = TransformedEnv(MetaWorldEnv("reach-v3", render=False))
        # a zero normalisation scale is the classic source of inf in observations
        env.append_transform(ObservationNorm(loc=torch.zeros(4), scale=torch.zeros(4), in_keys=[K.STATE_KEY],
                                             standard_normal=True))
        env.append_transform(FiniteObservationCheck())
        with pytest.raises(NonFiniteObservationError, match="'observation', 'state'"):
            env.reset()
