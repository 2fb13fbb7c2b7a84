"""edar_rl.agent: Agent save/load/wrap_env, MLPAgent, the benchmarks' envs through the agent."""

from __future__ import annotations

import importlib.util

import pytest
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase, check_env_specs
from torchrl.envs.utils import ExplorationType, set_exploration_type

from edar_rl import keys as K
from edar_rl.agent import Agent, MLPAgent
from edar_rl.checkpoint import CheckpointError
from edar_rl.context import ContextSpec
from edar_rl.data.synthetic import write_synthetic_dataset
from edar_rl.data.training_batches import context_shape, make_chunk_dataset
from edar_rl.modules import EDAR, EDARConfig
from edar_rl.policies import FlowBackboneConfig, HashedInstructionEncoder, LatentFlowPolicy, MLPChunkPolicy

H, A, N_EXEC = 8, 4, 3


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("agent") / "ds", image_size=16)


def _edar(context_tokens: tuple[int, int]) -> EDAR:
    torch.manual_seed(0)
    cfg = EDARConfig.from_preset("cpu_tiny", action_dim=A, chunk_size=H, context_dim=context_tokens[1],
                                 num_context_tokens=context_tokens[0])
    return EDAR(cfg).eval()


class _ReachStandIn(EnvBase):
    """A 4-d point that moves by the action, with Meta-World's observation layout (state, 39-d sim state)."""

    def __init__(self):
        super().__init__(batch_size=())
        self.observation_spec = Composite({
            K.STATE_KEY: Unbounded(shape=(4,)), K.SIM_STATE_KEY: Unbounded(shape=(39,)),
            K.INSTRUCTION_KEY: NonTensor(shape=()),
        })
        self.action_spec = Bounded(-1.0, 1.0, shape=(A,))
        self.reward_spec = Unbounded(shape=(1,))
        self.full_done_spec = Composite(
            {k: Bounded(0, 1, shape=(1,), dtype=torch.bool) for k in (K.DONE_KEY, K.TERMINATED_KEY, K.TRUNCATED_KEY)}
        )
        self.actions: list[torch.Tensor] = []

    def _obs(self):
        sim = torch.cat([self.pos, torch.arange(35.0) / 35])
        td = TensorDict({K.STATE_KEY: self.pos.clone(), K.SIM_STATE_KEY: sim, K.INSTRUCTION_KEY: "synthetic task 0",
                         K.TERMINATED_KEY: torch.tensor([False]), K.TRUNCATED_KEY: torch.tensor([False])})
        td.set(K.DONE_KEY, td.get(K.TERMINATED_KEY) | td.get(K.TRUNCATED_KEY))
        return td

    def _reset(self, tensordict=None, **kwargs):
        self.pos = torch.zeros(4)
        return self._obs()

    def _step(self, tensordict: TensorDictBase):
        action = tensordict.get(K.ACTION_KEY)
        self.actions.append(action.clone())
        self.pos = self.pos + 0.1 * action
        td = self._obs()
        td.set(K.REWARD_KEY, -self.pos.norm().reshape(1))
        return td

    def _set_seed(self, seed):
        pass


def _agent(data_dir, interface: str) -> Agent:
    spec = ContextSpec(kind="sim_state")
    ds = make_chunk_dataset(data_dir, spec, chunk_size=H, seed=0)
    n, d = context_shape(ds, spec)
    edar = _edar((n, d)) if interface == "latent" else None
    tokens = (edar.config.num_latent_tokens, edar.config.latent_dim) if edar is not None else (H, A)
    cfg = FlowBackboneConfig.from_preset("cpu_tiny", num_tokens=tokens[0], token_dim=tokens[1], context_dim=d,
                                         num_context_tokens=n, state_dim=4, instruction_dim=16)
    policy = LatentFlowPolicy(cfg, interface=interface, num_inference_steps=2)
    policy.fit_target_statistics(torch.randn(64, *tokens) * 0.5 + 0.1)
    return Agent(policy, edar, context=spec, normalization=ds.normalizer, instruction={"kind": "hashed", "dim": 16},
                 n_exec=N_EXEC, chunk_size=H, action_dim=A)


def _executed(agent: Agent, steps: int = 2) -> torch.Tensor:
    base = _ReachStandIn()
    env = agent.wrap_env(base)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        env.rollout(steps, agent.actor(), break_when_any_done=False)
    return torch.stack(base.actions)


class TestAgent:
    @pytest.mark.parametrize("interface", ["latent", "raw_chunk"])
    def test_save_load_round_trip_acts_identically(self, data_dir, tmp_path, interface):
        agent = _agent(data_dir, interface)
        agent.save_pretrained(tmp_path / "agent")
        again = Agent.from_pretrained(tmp_path / "agent")
        assert again.context == agent.context and again.n_exec == N_EXEC and again.action_dim == A
        assert again.normalization.to_dict() == agent.normalization.to_dict()
        assert (again.edar is None) == (interface == "raw_chunk")
        for k, v in agent.policy.state_dict().items():
            assert torch.equal(v, again.policy.state_dict()[k]), k
        torch.testing.assert_close(_executed(again), _executed(agent))

    def test_wrap_env_runs_chunks_through_the_decoder(self, data_dir):
        agent = _agent(data_dir, "latent")
        env = agent.wrap_env(_ReachStandIn())
        check_env_specs(env)
        assert env.full_action_spec[K.LATENT_KEY].shape == (agent.edar.config.num_latent_tokens,
                                                            agent.edar.config.latent_dim)
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            td = env.rollout(2, agent.actor(), break_when_any_done=False)
        # what the stand-in executed: the decoded latent, un-normalised and clipped, n_exec steps per chunk
        with torch.no_grad():
            chunk = agent.edar.decode_actions(td.get(K.LATENT_KEY))[:, :N_EXEC]
        expected = agent.normalization.unnormalize_action(chunk).clamp(-1, 1)
        torch.testing.assert_close(td.get(("next", K.EXECUTED_CHUNK_KEY)), expected, atol=1e-5, rtol=1e-4)
        # the policy saw the normalised state the ObservationNorm wrote, not the raw one
        raw = td.get(K.STATE_KEY)
        torch.testing.assert_close(td.get(K.STATE_NORM_KEY), agent.normalization.normalize_state(raw))

    def test_state_extra_appends_the_same_normalised_goal_in_training_and_acting(self, data_dir):
        from edar_rl.data.training_batches import sample_batch

        spec = ContextSpec(kind="images", camera_names=("corner", "corner2"), image_size=16, state_extra=((36, 39),))
        ds = make_chunk_dataset(data_dir, ContextSpec(kind="sim_state"), chunk_size=H, seed=0)
        batch = sample_batch(ds, spec, 5, torch.Generator().manual_seed(0))
        norm = ds.normalizer
        torch.testing.assert_close(batch.get(K.STATE_NORM_KEY), torch.cat(
            [norm.normalize_state(batch.get(K.STATE_KEY)), norm.normalize("sim_state", batch.get(K.SIM_STATE_KEY))[:, 36:39]], -1))
        assert spec.policy_state_dim(4) == 7
        # on the env: the same layout after the ObservationNorms (here a sim_state agent with the option)
        agent = _agent(data_dir, "raw_chunk")
        agent.context = ContextSpec(kind="sim_state", state_extra=((36, 39),))
        cfg = agent.policy.backbone_config.replace(state_dim=7)
        agent.policy = LatentFlowPolicy(cfg, interface="raw_chunk", num_inference_steps=2)
        env = agent.wrap_env(_ReachStandIn())
        check_env_specs(env)
        assert env.observation_spec[K.STATE_NORM_KEY].shape == (7,)
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            td = env.rollout(2, agent.actor(), break_when_any_done=False)
        sim = norm.normalize("sim_state", td.get(K.SIM_STATE_KEY))
        torch.testing.assert_close(td.get(K.STATE_NORM_KEY),
                                   torch.cat([norm.normalize_state(td.get(K.STATE_KEY)), sim[..., 36:39]], -1))

    def test_wrap_env_refuses_other_action_dim(self, data_dir):
        agent = _agent(data_dir, "raw_chunk")
        agent.action_dim = 7
        with pytest.raises(ValueError, match="acts with 7-d actions.*env takes 4-d"):
            agent.wrap_env(_ReachStandIn())

    def test_latent_agent_without_edar_folder_is_refused(self, data_dir, tmp_path):
        import shutil

        agent = _agent(data_dir, "latent")
        agent.save_pretrained(tmp_path / "agent")
        shutil.rmtree(tmp_path / "agent" / "edar")
        with pytest.raises(FileNotFoundError, match="no frozen EDAR"):
            Agent.from_pretrained(tmp_path / "agent")


class TestMLPAgent:
    def test_round_trip_and_acting(self, data_dir, tmp_path):
        spec = ContextSpec(kind="sim_state")
        ds = make_chunk_dataset(data_dir, spec, chunk_size=H, seed=0)
        torch.manual_seed(0)
        policy = MLPChunkPolicy(4, context_shape(ds, spec), 16, H, A, hidden_dim=8, depth=1)
        agent = MLPAgent(policy, None, context=spec, normalization=ds.normalizer,
                         instruction={"kind": "hashed", "dim": 16}, n_exec=N_EXEC, chunk_size=H, action_dim=A)
        agent.save_pretrained(tmp_path / "mlp")
        again = MLPAgent.from_pretrained(tmp_path / "mlp")
        assert type(again.action_transform()).__name__ == "RawChunkTransform"
        executed = _executed(again, steps=1)
        # the first chunk the MLP predicts from the reset observation, un-normalised and clipped
        env = again.wrap_env(_ReachStandIn())
        obs = env.reset()
        with torch.no_grad():
            chunk = policy(obs.get(K.VISUAL_TOKENS_KEY), obs.get(K.STATE_NORM_KEY),
                           HashedInstructionEncoder(16).encode(["synthetic task 0"])[0])
        torch.testing.assert_close(executed, again.normalization.unnormalize_action(chunk[:N_EXEC]).clamp(-1, 1))
        with pytest.raises(CheckpointError, match="'mlp_chunk_policy' checkpoint, but a 'latent_flow_policy'"):
            Agent.from_pretrained(tmp_path / "mlp")  # an MLP folder is not a flow-policy folder


def _seven_dof_agent(context: ContextSpec, context_tokens: tuple[int, int], state_dim: int) -> Agent:
    """An untrained latent agent with LIBERO's / CALVIN's 7-d actions (the benchmarks' env glue is tested)."""
    from edar_rl.normalization import NormalizationStats

    torch.manual_seed(0)
    n, d = context_tokens
    edar = EDAR(EDARConfig.from_preset("cpu_tiny", action_dim=7, chunk_size=8, context_dim=d, num_context_tokens=n))
    backbone = FlowBackboneConfig.from_preset("cpu_tiny", num_tokens=4, token_dim=7, context_dim=d,
                                              num_context_tokens=n, state_dim=state_dim, instruction_dim=16)
    stats = NormalizationStats.from_data(action=torch.rand(200, 7) * 0.4 - 0.2, state=torch.randn(200, state_dim),
                                         sim_state=torch.randn(200, 39))
    return Agent(LatentFlowPolicy(backbone, num_inference_steps=2), edar, context=context, normalization=stats,
                 instruction={"kind": "hashed", "dim": 16}, n_exec=4, chunk_size=8, action_dim=7)


class TestAgentBenchmarks:
    def test_dispatch_and_refusals(self, tmp_path):
        from edar_rl.agent import AgentEnvFactory

        agent = _seven_dof_agent(ContextSpec(kind="sim_state"), (5, 18), 8)
        with pytest.raises(ValueError, match="Unknown benchmark 'maniskill'"):
            agent.make_env("maniskill", "x")
        # a 39-d state is not LIBERO's privileged observation (the MuJoCo state differs per scene): said before
        # any simulator
        with pytest.raises(ValueError, match="the agent holds a 39-d simulator state, not LIBERO's 50-d privileged "
                                             "observation .*sim_state=privileged .*context=images"):
            agent.make_env("libero", "libero_spatial/0")
        agent.save_pretrained(tmp_path / "agent")
        factory = AgentEnvFactory(str(tmp_path / "agent"), benchmark="libero", max_episode_steps=None)
        with pytest.raises(ValueError, match="not LIBERO's 50-d privileged observation"):
            factory("libero_spatial/0", 0, 0)
        import pickle

        assert pickle.loads(pickle.dumps(factory)) == factory  # workers receive it

    def test_libero_env_renders_like_libero_datasets(self, monkeypatch):
        import edar_rl.envs.libs.libero as libero_mod

        made = {}

        class Stop(Exception):
            pass

        def fake_env(suite, task_id, **kwargs):  # stands in for the simulator: records what the agent asks for
            made.update(kwargs, suite=suite, task_id=task_id)
            raise Stop

        monkeypatch.setattr(libero_mod, "LiberoEnv", fake_env)
        spec = ContextSpec(kind="images", camera_names=("image", "wrist_image"), image_size=32,
                           encoder="offline", encoder_kwargs={"token_grid": 2})
        agent = _seven_dof_agent(spec, (8, 128), 8)
        with pytest.raises(Stop):
            agent.make_env("libero", "libero_spatial/3")
        assert made["render_quality"] == "default" and made["camera_names"] == ("agentview", "robot0_eye_in_hand")
        assert (made["suite"], made["task_id"], made["image_size"]) == ("libero_spatial", 3, 32)
        with pytest.raises(Stop):
            agent.make_libero_env("libero_spatial/3", render_quality="fast")
        assert made["render_quality"] == "fast"

    def test_privileged_state_agent_asks_libero_for_its_layout(self, monkeypatch):
        import edar_rl.envs.libs.libero as libero_mod
        from edar_rl.envs.libs.libero_state import LIBERO_PRIVILEGED_DIM, LIBERO_PRIVILEGED_SEGMENTS
        from edar_rl.normalization import NormalizationStats

        made = {}

        class Stop(Exception):
            pass

        def fake_env(suite, task_id, **kwargs):
            made.update(kwargs)
            raise Stop

        monkeypatch.setattr(libero_mod, "LiberoEnv", fake_env)
        agent = _seven_dof_agent(ContextSpec(kind="sim_state", segments=LIBERO_PRIVILEGED_SEGMENTS), (7, 8), 8)
        agent.normalization = NormalizationStats.from_data(
            action=torch.rand(50, 7), state=torch.randn(50, 8), sim_state=torch.randn(50, LIBERO_PRIVILEGED_DIM))
        with pytest.raises(Stop):
            agent.make_env("libero", "libero_object/2")
        assert made["sim_state"] == "privileged"

    @pytest.mark.calvin
    @pytest.mark.slow
    @pytest.mark.skipif(importlib.util.find_spec("calvin_env") is None, reason="needs calvin_env (README)")
    def test_calvin_chain_through_the_agent(self, tmp_path):
        from edar_rl.agent import AgentEnvFactory, AgentPolicyFactory
        from edar_rl.eval.calvin import evaluate_calvin
        from edar_rl.vision import CALVIN_STATE_SEGMENTS

        spec = ContextSpec(kind="sim_state", segments=CALVIN_STATE_SEGMENTS)
        _seven_dof_agent(spec, (6, 8), 15).save_pretrained(tmp_path / "agent")
        agent_dir = str(tmp_path / "agent")
        summary = evaluate_calvin(AgentEnvFactory(agent_dir, benchmark="calvin"), policy_factory=AgentPolicyFactory(agent_dir),
                                  num_chains=1, max_steps=3, num_workers=0, out_dir=tmp_path / "eval")
        (chain,) = summary["episodes"]
        assert "error" not in chain and chain["completed"] == 0  # an untrained policy, 3 chunks
        assert chain["subtasks"][0] == {"subtask": chain["sequence"][0], "success": False, "length": 3, "env_steps": 12}

    @pytest.mark.libero
    @pytest.mark.slow
    @pytest.mark.skipif(importlib.util.find_spec("libero") is None, reason="needs LIBERO (the libero extra)")
    def test_libero_episode_through_the_agent(self, tmp_path):
        from edar_rl.agent import AgentEnvFactory, AgentPolicyFactory
        from edar_rl.eval.libero import evaluate_libero

        # LeRobot's LIBERO view names: rendered by the cameras agentview / robot0_eye_in_hand
        spec = ContextSpec(kind="images", camera_names=("image", "wrist_image"), image_size=32,
                           encoder="offline", encoder_kwargs={"token_grid": 2})
        probe = spec.image_encoder(torch.zeros(1, 2, 3, 32, 32, dtype=torch.uint8))  # (1, N, D) tokens
        n, d = probe.shape[-2:]
        _seven_dof_agent(spec, (int(n), int(d)), 8).save_pretrained(tmp_path / "agent")
        agent_dir = str(tmp_path / "agent")
        summary = evaluate_libero(AgentEnvFactory(agent_dir, benchmark="libero", max_episode_steps=8),
                                  policy_factory=AgentPolicyFactory(agent_dir), suites=["libero_spatial"], task_ids=[0],
                                  num_init_states=1, num_workers=0)
        (episode,) = summary["episodes"]
        assert "error" not in episode and episode["env_steps"] == 8 and episode["length"] == 2
