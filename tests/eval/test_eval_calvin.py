"""CALVIN protocol: the official chain generator (edar_rl.eval.calvin_chains, golden values) and the chain
bookkeeping (edar_rl.eval.calvin)."""

from __future__ import annotations

import hashlib
import json
import zlib

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase, StepCounter, TransformedEnv

from edar_rl.eval.calvin import EP_LEN, aggregate_calvin, calvin_chain_specs, calvin_markdown, evaluate_calvin
from edar_rl.eval.calvin_chains import (
    TASK_CATEGORIES,
    TASK_TRANSITIONS,
    check_sequence,
    decode_chains,
    encode_chains,
    fnv1_32,
    generate_sequences,
    get_sequences,
    initial_condition_to_obs,
    initial_states,
)
from edar_rl.keys import ACTION_KEY, DONE_KEY, INSTRUCTION_KEY, STATE_KEY, SUCCESS_KEY, TERMINATED_KEY, TRUNCATED_KEY

# Produced by running the original calvin_agent/evaluation/multistep_sequences.py and
# utils.get_env_state_for_initial_condition (pure-Python parts, pyhash replaced by FNV-1/32 seed 0).
GOLDEN_FIRST = [
    ({"led": 1, "lightbulb": 1, "slider": "left", "drawer": "open", "red_block": "slider_left",
      "blue_block": "table", "pink_block": "slider_right", "grasped": 0},
     ("rotate_blue_block_right", "move_slider_right", "lift_red_block_slider", "place_in_slider",
      "turn_off_lightbulb")),
    ({"led": 1, "lightbulb": 1, "slider": "right", "drawer": "open", "red_block": "slider_right",
      "blue_block": "table", "pink_block": "slider_left", "grasped": 0},
     ("turn_off_led", "push_into_drawer", "lift_blue_block_drawer", "place_in_slider", "close_drawer")),
    ({"led": 0, "lightbulb": 1, "slider": "right", "drawer": "closed", "red_block": "table",
      "blue_block": "slider_right", "pink_block": "slider_left", "grasped": 0},
     ("lift_pink_block_slider", "place_in_slider", "open_drawer", "rotate_red_block_right",
      "lift_red_block_table")),
]
GOLDEN_SHA256 = "840cb992c69ce9b6d59f6020966b6300c15233f8e0b9667b6486c1962424d308"
GOLDEN_SCENE_0 = [0.28, 0.22, 0.0, 0.088, 1.0, 1.0, -0.240851662, 0.0924044687, 0.460990009, 0.0, 0.0,
                  1.8859410064104645, 0.229995412, -0.11999514, 0.45999001, 0.0, 0.0, 1.488143437705632,
                  0.070341633, 0.0924044687, 0.460990009, 0.0, 0.0, 1.4683986863194542]


class TestSequenceGenerator:
    def test_golden_chains(self):
        seqs = get_sequences(1000)
        assert len(seqs) == 1000
        assert seqs[:3] == GOLDEN_FIRST
        digest = hashlib.sha256(json.dumps([[s, list(q)] for s, q in seqs]).encode()).hexdigest()
        assert digest == GOLDEN_SHA256

    def test_generator_reproduces_the_table(self):
        # The generator draws every initial state's chains from its own RandomState, then shuffles the
        # 1000 pairs once: regenerating a spread of 12 of the 192 states (all of them is a minute of
        # rejection sampling) and undoing the shuffle checks its draws, its per-state counts and its
        # shuffle against the golden table.
        from edar_rl.eval.calvin_chains import _chains_for_state

        table = get_sequences(1000)
        order = np.arange(1000)
        np.random.RandomState(0).shuffle(order)  # the legacy shuffle draws the same for a list and an array
        unshuffled = [None] * 1000
        for position, origin in enumerate(order):
            unshuffled[origin] = table[position]
        states = initial_states()
        counts = [len(part) for part in np.array_split(np.arange(1000), len(states))]
        for i in range(0, len(states), 16):
            start = sum(counts[:i])
            expected = [(states[i], seq) for seq in _chains_for_state(states[i], counts[i], i)]
            assert unshuffled[start : start + counts[i]] == expected, i
        assert generate_sequences(5) == generate_sequences(5) and len(generate_sequences(5)) == 5

    def test_encode_roundtrip(self):
        chains = get_sequences(1000)[:20]
        assert decode_chains(encode_chains(chains)) == chains

    def test_every_chain_valid(self):
        for state, seq in get_sequences(1000):
            assert check_sequence(state, seq) and len(seq) == 5

    def test_tables(self):
        assert len(TASK_TRANSITIONS) == 34 and set(TASK_CATEGORIES) == set(TASK_TRANSITIONS)
        assert len(initial_states()) == 192

    def test_check_sequence_rejects(self):
        state = GOLDEN_FIRST[0][0]
        # led is 1: turning it on does not apply.
        assert not check_sequence(state, ["turn_on_led"])
        # Same category twice (lightbulb and led are both category 8).
        assert not check_sequence(state, ["turn_off_led", "turn_off_lightbulb"])
        assert check_sequence(state, ["turn_off_led"])

    def test_initial_pose_golden(self):
        state = GOLDEN_FIRST[0][0]
        assert fnv1_32(str(state.values())) == 2138410836
        robot, scene = initial_condition_to_obs(state)
        assert robot.shape == (15,) and scene.shape == (24,)
        np.testing.assert_allclose(scene, GOLDEN_SCENE_0, rtol=0, atol=1e-12)
        with pytest.raises(KeyError, match="lacks.*led"):
            initial_condition_to_obs({k: v for k, v in state.items() if k != "led"})

    def test_fnv1_32_reference(self):
        # Naive reference: FNV-1 over UTF-16-LE code units, initial value 0.
        def naive(s):
            h = 0
            for ch in s:
                for b in (ord(ch) & 0xFF, ord(ch) >> 8):
                    h = (h * 16777619) % 2**32
                    h ^= b
            return h

        for s in ["", "a", "dict_values([0, 1, 'left'])", "éü"]:
            assert fnv1_32(s) == naive(s)


SOLVABLE_STEPS = 7  # the fake oracle's subtasks succeed after this many steps
# The fake's per-subtask budget: the real env's is EP_LEN (360); smaller keeps the test fast.
FAKE_SUBTASK_STEPS = 30


def _solvable(subtask: str) -> bool:
    return zlib.crc32(subtask.encode()) % 4 != 0  # a scripted, fixed subset of the 34 subtasks


class FakeCalvinEnv(EnvBase):
    """Stand-in for CalvinWrapper: same reset/set_subtask contract, a scripted oracle.

    A subtask listed by ``_solvable`` succeeds after ``SOLVABLE_STEPS`` steps, the others never
    do; each subtask is truncated at ``max_episode_steps`` steps since it started.
    """

    def __init__(self, max_episode_steps: int = FAKE_SUBTASK_STEPS):
        super().__init__(batch_size=())
        self.max_episode_steps = max_episode_steps
        self.observation_spec = Composite({STATE_KEY: Unbounded(shape=(2,)), INSTRUCTION_KEY: NonTensor(shape=())})
        self.action_spec = Bounded(-1.0, 1.0, shape=(1,))
        self.reward_spec = Unbounded(shape=(1,))
        self.full_done_spec = Composite(
            {k: Bounded(0, 1, shape=(1,), dtype=torch.bool) for k in (DONE_KEY, TERMINATED_KEY, TRUNCATED_KEY)}
        )
        self.full_observation_spec[SUCCESS_KEY] = Bounded(0, 1, shape=(1,), dtype=torch.bool)
        self.scene_resets: list[np.ndarray] = []
        self.steps_per_subtask: list[tuple[str, int]] = []

    def _obs(self, success=False, truncated=False):
        td = TensorDict({STATE_KEY: torch.zeros(2), INSTRUCTION_KEY: self.subtask,
                         SUCCESS_KEY: torch.tensor([success]), TERMINATED_KEY: torch.tensor([success]),
                         TRUNCATED_KEY: torch.tensor([truncated and not success])})
        td.set(DONE_KEY, td.get(TERMINATED_KEY) | td.get(TRUNCATED_KEY))
        return td

    def _begin(self, subtask):
        self.subtask, self.elapsed = subtask, 0
        self.steps_per_subtask.append([subtask, 0])

    def _reset(self, tensordict=None, *, robot_obs=None, scene_obs=None, subtask=None, episode_index=None, **kw):
        self.scene_resets.append(np.asarray(scene_obs))
        self._begin(subtask)
        return self._obs()

    def set_subtask(self, subtask):
        self._begin(subtask)
        return self._obs()

    def _step(self, td):
        self.elapsed += 1
        self.steps_per_subtask[-1][1] = self.elapsed
        success = _solvable(self.subtask) and self.elapsed >= SOLVABLE_STEPS
        out = self._obs(success, truncated=self.elapsed >= self.max_episode_steps)
        out.set("reward", torch.tensor([float(success)]))
        return out

    def _set_seed(self, seed):
        pass


ENVS: list[FakeCalvinEnv] = []


def fake_factory(task, episode_index, seed):
    base = FakeCalvinEnv()
    ENVS.append(base)
    return TransformedEnv(base, StepCounter())  # a transform whose reset hook must run per subtask


def zero_policy(td):
    td.set(ACTION_KEY, torch.zeros(1))
    return td


class TestChainBookkeeping:
    def test_chains_stop_at_first_failure(self, tmp_path):
        ENVS.clear()
        n = 12
        summary = evaluate_calvin(fake_factory, policy=zero_policy, num_chains=n, num_workers=0, out_dir=tmp_path)
        assert calvin_chain_specs(1)[0].max_steps == EP_LEN  # the policy-step cap defaults to 360
        chains = get_sequences(1000)[:n]
        expected = []
        for state, seq in chains:
            k = 0
            while k < 5 and _solvable(seq[k]):
                k += 1
            expected.append(k)
        assert [r["completed"] for r in summary["episodes"]] == expected
        assert 0 < min(expected) or max(expected) > 0  # the scripted subset is neither empty nor full
        assert len(set(expected)) > 1
        # Aggregation == naive counting.
        for k in range(1, 6):
            assert summary["chain_sr"][str(k)] == pytest.approx(sum(c >= k for c in expected) / n)
        assert summary["avg_len"] == pytest.approx(sum(expected) / n)
        for env, (state, seq), k, rec in zip(ENVS, chains, expected, summary["episodes"]):
            # One scene reset per chain, to the chain's initial pose.
            assert len(env.scene_resets) == 1
            np.testing.assert_array_equal(env.scene_resets[0], initial_condition_to_obs(state)[1])
            # Subtasks attempted: the completed ones plus the failing one, which ran its whole budget.
            attempted = seq[: min(k + 1, 5)]
            assert [s for s, _ in env.steps_per_subtask] == list(attempted)
            assert [s["subtask"] for s in rec["subtasks"]] == list(attempted)
            for (s, steps), sub in zip(env.steps_per_subtask, rec["subtasks"]):
                assert steps == (SOLVABLE_STEPS if _solvable(s) else FAKE_SUBTASK_STEPS)
                assert sub["length"] == steps  # StepCounter / rollout restarted for every subtask
            assert rec["success"] == (k == 5)
        md = (tmp_path / "results.md").read_text()
        assert "| 1/5 | 2/5 | 3/5 | 4/5 | 5/5 | Avg. Len. |" in md
        saved = json.loads((tmp_path / "results.json").read_text())
        assert saved["avg_len"] == pytest.approx(summary["avg_len"]) and len(saved["episodes"]) == n

    def test_video_failure_keeps_the_chain(self, tmp_path):
        # the fake renders no images: the chain's record is complete, the video failure beside it
        plain = evaluate_calvin(fake_factory, policy=zero_policy, num_chains=2, num_workers=0)
        filmed = evaluate_calvin(fake_factory, policy=zero_policy, num_chains=2, num_workers=0, out_dir=tmp_path,
                                 video_episodes=[1], max_retries=0)
        rec = filmed["episodes"][1]
        assert "Video requested" in rec["video_error"] and "error" not in rec and rec["attempts"] == 1
        assert [r["completed"] for r in filmed["episodes"]] == [r["completed"] for r in plain["episodes"]]
        assert rec["subtasks"] == plain["episodes"][1]["subtasks"]

    def test_aggregate_counts(self):
        recs = [{"completed": c, "subtasks": []} for c in (0, 1, 5, 3)]
        s = aggregate_calvin(recs)
        assert s["chain_sr"] == {"1": 0.75, "2": 0.5, "3": 0.5, "4": 0.25, "5": 0.25}
        assert s["avg_len"] == pytest.approx(9 / 4)
        assert "Avg. Len." in calvin_markdown(s)

    def test_specs_are_a_prefix_of_the_official_list(self):
        specs = calvin_chain_specs(5, seed=10)
        assert [tuple(s.payload["sequence"]) for s in specs] == [q for _, q in GOLDEN_FIRST] + [
            q for _, q in get_sequences(1000)[3:5]
        ]
        assert [s.seed for s in specs] == list(range(10, 15))
        with pytest.raises(ValueError, match="num_chains"):
            calvin_chain_specs(1001)

    def test_env_without_set_subtask(self):
        from edar_rl.eval.calvin import _start_next_subtask

        with pytest.raises(TypeError, match="set_subtask"):
            _start_next_subtask(TransformedEnv(_NoSubtask(), StepCounter()), "open_drawer")


class _NoSubtask(FakeCalvinEnv):
    set_subtask = None
