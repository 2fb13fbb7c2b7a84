"""The one missing-key error: its message shape over every kind of source it lists."""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.data import Composite, Unbounded

from edar_rl.errors import keys_present, missing_key_error


class TestKeysPresent:
    def test_sources(self):
        td = TensorDict({("observation", "state"): torch.zeros(1), "action": torch.zeros(1)}, [])
        assert keys_present(td) == [("observation", "state"), "action"]  # nested leaves, sorted by str
        spec = Composite({("a", "b"): Unbounded(shape=(1,)), "c": Unbounded(shape=(1,))}, shape=())
        assert keys_present(spec) == [("a", "b"), "c"]
        assert keys_present({"z": 1, "a": 2}) == ["a", "z"]
        assert keys_present({"y", "x"}) == ["x", "y"]


class TestMissingKeyError:
    def test_message(self):
        err = missing_key_error("T needs 'x'.", TensorDict({"y": torch.zeros(1)}, []), hint="Pass x_key=.")
        assert isinstance(err, KeyError)
        assert err.args[0] == "T needs 'x'. Keys present: ['y']. Pass x_key=."
        assert missing_key_error("npz misses ['a']", ["b"], noun="Arrays").args[0] == (
            "npz misses ['a']. Arrays present: ['b']."
        )
