"""MAPPO pieces on synthetic tensordicts: GAE, value normalisation, the update, one value call per batch."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.modules import MultiAgentMLP

from marl_vlcm.algorithms.actor import ActorConfig, make_actor
from marl_vlcm.algorithms.mappo import Mappo, MappoConfig, minibatch_indices
from marl_vlcm.critics import WorldInfo, make_critic
from marl_vlcm.critics.mlp.config import MlpCriticConfig
from marl_vlcm.envs.torchrl_env import make_train_env
from marl_vlcm.keys import ACTION, AGENTS, OBSERVATION, REWARD, STATE, STATE_VALUE

B, T, N, OBS, STATE_DIM = 3, 6, 2, 5, 7


class FakeEnv:
    """Just the specs ``make_actor`` reads."""

    def __init__(self, discrete: bool) -> None:
        self.observation_spec = Composite({AGENTS: Composite({"observation": Unbounded((N, OBS))}, shape=(N,))})
        action = Categorical(4, shape=(N,)) if discrete else Bounded(-1.0, 1.0, (N, 2))
        self.full_action_spec = Composite({AGENTS: Composite({"action": action}, shape=(N,))})


def synthetic_batch(actor, seed: int = 0) -> TensorDict:
    """A ``[B, T]`` rollout with random observations, rewards and one episode end per env."""
    g = torch.Generator().manual_seed(seed)
    done = torch.zeros(B, T, 1, dtype=torch.bool)
    done[:, T // 2] = True
    td = TensorDict({
        OBSERVATION: torch.randn(B, T, N, OBS, generator=g), STATE: torch.randn(B, T, STATE_DIM, generator=g),
        "next": {OBSERVATION: torch.randn(B, T, N, OBS, generator=g),
                 STATE: torch.randn(B, T, STATE_DIM, generator=g),
                 REWARD: torch.randn(B, T, 1, 1, generator=g).expand(B, T, N, 1).clone(),
                 "done": done, "terminated": done.clone()},
    }, batch_size=[B, T])
    with torch.no_grad():
        actor(td)
    return td


def make_learner(discrete: bool = False, autocast: torch.dtype | None = None, **overrides) -> Mappo:
    torch.manual_seed(0)
    actor = make_actor(ActorConfig(hidden=[16]), FakeEnv(discrete))
    critic = make_critic(MlpCriticConfig(hidden=[16]), WorldInfo("fake", N, OBS, STATE_DIM))
    return Mappo(MappoConfig(**{"epochs": 2, "minibatches": 2, **overrides}), actor, critic, 1e-3, 1e-3,
                 autocast=autocast)


def reference_gae(reward, value, next_value, done, terminated, gamma, lmbda):
    """Textbook GAE over the last-but-one dim, reset at ``done``, bootstrapping unless ``terminated``."""
    advantage = torch.zeros_like(value)
    running = torch.zeros_like(value[:, 0])
    for t in reversed(range(value.shape[1])):
        delta = reward[:, t] + gamma * next_value[:, t] * (~terminated[:, t]) - value[:, t]
        running = delta + gamma * lmbda * (~done[:, t]) * running
        advantage[:, t] = running
    return advantage


def test_gae_matches_reference_and_broadcasts_team_done() -> None:
    learner = make_learner()
    td = synthetic_batch(learner.actor)
    learner.advantages(td)
    done = td["next", "done"].unsqueeze(-2).expand(B, T, N, 1)
    expected = reference_gae(td["next", *REWARD], td[STATE_VALUE], td["next", *STATE_VALUE], done,
                             td["next", "terminated"].unsqueeze(-2).expand(B, T, N, 1), 0.99, 0.95)
    torch.testing.assert_close(td["advantage"], expected)
    torch.testing.assert_close(td["value_target"], expected + td[STATE_VALUE])


def test_values_come_from_one_critic_call_per_batch() -> None:
    learner = make_learner()
    calls = []
    learner.critic.register_forward_hook(lambda *_: calls.append(1))
    td = synthetic_batch(learner.actor)
    learner.advantages(td)
    assert len(calls) == 1
    with torch.no_grad():
        root = learner.critic(td.select(STATE).clone())[STATE_VALUE]
        nxt = learner.critic(td["next"].select(STATE).clone())[STATE_VALUE]
    torch.testing.assert_close(td[STATE_VALUE], root)
    torch.testing.assert_close(td["next", *STATE_VALUE], nxt)


def test_value_norm_normalises_targets_and_predictions() -> None:
    learner = make_learner()
    target = torch.full((10, N, 1), 100.0) + torch.randn(10, N, 1)
    pred = torch.zeros(10, N, 1)
    norm_target, norm_pred, _ = learner.loss._critic_loss_inputs(target, pred, None)
    # The running stats moved towards the targets: normalised targets are much smaller than raw ones.
    assert norm_target.abs().mean() < target.abs().mean() / 2
    torch.testing.assert_close(learner.value_norm.denormalize(norm_pred), pred, atol=1e-3, rtol=1e-3)


def test_update_trains_actor_and_critic_and_reduces_value_loss() -> None:
    for discrete in (False, True):
        learner = make_learner(discrete, epochs=20, minibatches=1)
        td = synthetic_batch(learner.actor)
        before = {k: v.clone() for k, v in learner.state_dict().items() if "actor" in k or "critic" in k}
        learner.advantages(td)
        first = learner.update(td, torch.Generator().manual_seed(0))
        assert all(key in first for key in ("loss_objective", "loss_critic", "entropy", "actor_grad_norm",
                                            "critic_grad_norm"))
        after = learner.state_dict()
        assert any(not torch.equal(before[k], after[k]) for k in before if "actor" in k)
        assert any(not torch.equal(before[k], after[k]) for k in before if "critic" in k)
        again = learner.update(td, torch.Generator().manual_seed(0))
        assert again["loss_critic"] < first["loss_critic"]


def test_actor_and_critic_have_their_own_learning_rates() -> None:
    learner = make_learner()
    lrs = [group["lr"] for group in learner.optimizer.param_groups]
    assert len(lrs) == 2
    actor_ids = {id(p) for p in learner.actor.parameters()}
    assert {id(p) for p in learner.optimizer.param_groups[0]["params"]} == actor_ids


def test_actor_outputs_match_action_spec() -> None:
    for discrete, shape in ((True, (B, T, N)), (False, (B, T, N, 2))):
        actor = make_actor(ActorConfig(hidden=[8], agent_id=True, share_params=False), FakeEnv(discrete))
        td = synthetic_batch(actor)
        assert td[ACTION].shape == shape
        if not discrete:
            assert td[ACTION].abs().max() <= 1.0


def test_bf16_learner_keeps_the_state_layout_and_writes_fp32() -> None:
    fp32, bf16 = make_learner(), make_learner(autocast=torch.bfloat16)
    assert list(bf16.state_dict()) == list(fp32.state_dict())  # one checkpoint layout in every precision
    td = synthetic_batch(bf16.actor)
    assert td[(AGENTS, "loc")].dtype == torch.float32
    for learner in (fp32, bf16):
        learner.advantages(td)
    with bf16.mixed_precision():  # the PPO steps' context: bf16 matmuls, fp32 outputs
        assert torch.is_autocast_enabled("cpu")
        mixed = bf16.critic(td.clone())[STATE_VALUE]
        dist = bf16.actor.get_dist(td.clone())
    assert mixed.dtype == torch.float32 and mixed.requires_grad and dist.loc.dtype == torch.float32
    exact = fp32.critic(td.clone())[STATE_VALUE]
    assert not torch.equal(mixed, exact)  # autocast ran: the values carry bf16 rounding
    torch.testing.assert_close(mixed, exact, atol=0.05, rtol=0.05)
    # outside the context (rollouts, valuation) the bf16 learner's networks are plain fp32
    torch.testing.assert_close(bf16.critic(td.clone())[STATE_VALUE], exact, rtol=0, atol=0)
    bf16.update(td, torch.Generator().manual_seed(0))
    assert all(p.dtype == torch.float32 for p in bf16.parameters())  # master weights stay fp32
    assert all(s.dtype == torch.float32 for state in bf16.optimizer.state.values() for s in state.values()
               if torch.is_tensor(s) and s.is_floating_point())


def test_minibatches_partition_states_and_keep_critic_groups_whole() -> None:
    g = torch.Generator().manual_seed(0)
    plain = minibatch_indices(120, 4, g)
    assert [len(p) for p in plain] == [30] * 4 and torch.equal(torch.cat(plain).sort().values, torch.arange(120))
    groups = torch.arange(120) // 7  # 18 groups of 7 states, one of 1
    parts = minibatch_indices(120, 4, g, groups)
    assert len(parts) == 4 and torch.equal(torch.cat(parts).sort().values, torch.arange(120))
    owners = [set(groups[p].tolist()) for p in parts]
    assert all(not (a & b) for i, a in enumerate(owners) for b in owners[i + 1:])  # no group split
    assert max(len(p) for p in parts) - min(len(p) for p in parts) <= 2 * 7
    assert minibatch_indices(120, 4, torch.Generator().manual_seed(1), groups)[0].tolist() != parts[0].tolist()
    with pytest.raises(ValueError, match="critic groups"):
        minibatch_indices(120, 40, g, groups)


def test_minibatch_views_hold_the_same_states_as_per_minibatch_gathers() -> None:
    learner = make_learner(minibatches=3)
    td = synthetic_batch(learner.actor)
    learner.advantages(td)
    flat, groups = learner.training_view(td)
    for groups in (None, torch.arange(flat.numel()) // 4):
        views = learner.minibatches(flat, torch.Generator().manual_seed(3), groups)
        parts = minibatch_indices(flat.numel(), 3, torch.Generator().manual_seed(3), groups)
        assert len(views) == len(parts)
        for view, part in zip(views, parts):
            assert (view == flat[part]).all()


def test_update_metrics_are_the_means_over_steps() -> None:
    learner = make_learner()
    steps = [{"loss_critic": torch.tensor(float(i)), "actor_grad_norm": torch.tensor(2.0 * i)} for i in range(4)]
    assert learner.mean_metrics(steps) == {"loss_critic": 1.5, "actor_grad_norm": 3.0}
    assert learner.optimizer.defaults["fused"]


@pytest.mark.parametrize("agent_id", [False, True])
def test_shared_actor_mlp_runs_like_multiagent_mlp(agent_id):
    """The direct forward of ``SharedMultiAgentMLP`` gives ``MultiAgentMLP``'s outputs and gradients, with the
    same state dict; an unshared network keeps the parent's forward."""
    from torchrl.modules import MultiAgentMLP

    from marl_vlcm.algorithms.actor import SharedMultiAgentMLP

    torch.manual_seed(0)
    actor = make_actor(ActorConfig(hidden=[16, 16], agent_id=agent_id), FakeEnv(discrete=False))
    net = next(m for m in actor.modules() if isinstance(m, SharedMultiAgentMLP))
    assert net._direct_layers is not None
    obs = torch.randn(7, N, OBS + (N if agent_id else 0))
    direct = net(obs)
    direct.square().sum().backward()
    grads = [p.grad.clone() for p in net.parameters()]
    net.zero_grad()
    parent = MultiAgentMLP.forward(net, obs)
    parent.square().sum().backward()
    assert torch.equal(direct, parent)
    assert all(torch.equal(a, p.grad) for a, p in zip(grads, net.parameters()))
    plain = MultiAgentMLP(n_agent_inputs=OBS, n_agent_outputs=4, n_agents=N, centralized=False, share_params=True,
                          num_cells=[16, 16], activation_class=torch.nn.Tanh)
    assert (list(SharedMultiAgentMLP(n_agent_inputs=OBS, n_agent_outputs=4, n_agents=N, centralized=False,
                                     share_params=True, num_cells=[16, 16],
                                     activation_class=torch.nn.Tanh).state_dict()) == list(plain.state_dict()))
    unshared = SharedMultiAgentMLP(n_agent_inputs=OBS, n_agent_outputs=4, n_agents=N, centralized=False,
                                   share_params=False, num_cells=[16], activation_class=torch.nn.Tanh)
    assert unshared._direct_layers is None
    with pytest.raises(ValueError, match="shape"):
        net(torch.randn(7, N + 1, obs.shape[-1]))


def test_checkpoint_holds_each_parameter_once():
    """The loss calls the actor and critic themselves; the learner's state dict lists them once (under
    ``actor.``/``critic.``), and loads with or without the loss's copies."""
    learner = make_learner()
    state = learner.state_dict()
    assert not [k for k in state if k.startswith("loss.actor_network") or k.startswith("loss.critic_network")]
    assert sum(p.numel() for p in learner.parameters()) == sum(v.numel() for k, v in state.items()
                                                               if k.startswith(("actor.", "critic.")))
    other = make_learner()
    other.load_state_dict(state)
    assert all(torch.equal(a, b) for a, b in zip(learner.state_dict().values(), other.state_dict().values()))


@pytest.mark.parametrize("share_params", [True, False])
def test_actor_orthogonal_init_reaches_the_parameters(share_params: bool) -> None:
    """MAPPO's init lands in MultiAgentMLP's parameter tensordict: every hidden weight (of every agent
    without sharing) has all singular values sqrt(2), the output layer 0.01, and biases are zero."""
    env = make_train_env("offroad-3ag", 2)
    actor = make_actor(ActorConfig(hidden=[32, 32], share_params=share_params), env)
    net = next(m for m in actor.modules() if isinstance(m, MultiAgentMLP))
    names = sorted({key[0] for key in net.params.keys(include_nested=True, leaves_only=True)}, key=int)
    for name in names:
        weight = net.params[name, "weight"]
        gain = 0.01 if name == names[-1] else math.sqrt(2)
        for agent_weight in weight.unbind(0) if weight.dim() == 3 else [weight]:
            torch.testing.assert_close(torch.linalg.svdvals(agent_weight),
                                       torch.full((min(agent_weight.shape),), gain), atol=1e-4, rtol=0)
        assert not net.params[name, "bias"].any()


def test_recurrent_actor_replays_its_rollout_as_sequences() -> None:
    """The PPO update's sequence pass gives the logits the rollout was sampled with, for chunks that start
    at a reset or mid-episode (from the recorded state), across episode ends inside a chunk."""
    from torchrl.modules import set_recurrent_mode

    from marl_vlcm.algorithms.actor import add_actor_inputs
    from marl_vlcm.keys import IS_INIT, RNN_STATE

    torch.manual_seed(0)
    env = make_train_env("rware-tiny-2ag", 3, seed=0, max_steps=7)
    actor = make_actor(ActorConfig(hidden=[16, 16], rnn=True, agent_id=True), env)
    add_actor_inputs(env, actor)
    with torch.no_grad():
        rollout = env.rollout(20, actor, break_when_any_done=False)
    assert int(rollout[IS_INIT].sum()) == 3 * 3  # episodes start at steps 0, 7, 14
    steps = ~rollout[IS_INIT][:, 1:].squeeze(-1)  # the state a step reads is the one the step before wrote
    torch.testing.assert_close(rollout[RNN_STATE][:, 1:][steps], rollout["next", *RNN_STATE][:, :-1][steps])
    assert rollout[RNN_STATE][rollout[IS_INIT].squeeze(-1)].abs().max() == 0
    sampled = torch.log_softmax(rollout[AGENTS, "logits"], -1)
    for start in (0, 3):
        chunk = rollout[:, start:start + 12].select(OBSERVATION, RNN_STATE, IS_INIT).clone()
        with torch.no_grad(), set_recurrent_mode(True):
            replayed = actor.get_dist(chunk).logits
        torch.testing.assert_close(replayed, sampled[:, start:start + 12], atol=1e-5, rtol=0)


def test_recurrent_update_trains_the_gru_on_chunks() -> None:
    from marl_vlcm.algorithms.actor import add_actor_inputs, recurrent_net

    torch.manual_seed(0)
    env = make_train_env("rware-tiny-2ag", 4, seed=0, max_steps=10)
    actor = make_actor(ActorConfig(hidden=[16, 16], rnn=True), env)
    add_actor_inputs(env, actor)
    critic = make_critic(MlpCriticConfig(hidden=[16]),
                         WorldInfo("rware-tiny-2ag", 2, 0, env.observation_spec[STATE].shape[-1]))
    learner = Mappo(MappoConfig(epochs=1, minibatches=2, chunk_length=5), actor, critic, 1e-2, 1e-3)
    with torch.no_grad():
        batch = env.rollout(20, actor, break_when_any_done=False)
    learner.advantages(batch)
    flat, _ = learner.training_view(batch)
    assert flat.shape == (16, 5)
    before = [p.clone() for p in recurrent_net(actor).gru.parameters()]
    learner.update(batch, torch.Generator().manual_seed(0))
    assert all(not torch.equal(a, b) for a, b in zip(before, recurrent_net(actor).gru.parameters()))
