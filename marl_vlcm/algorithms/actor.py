"""Decentralized MAPPO actors: a per-agent MLP (``MultiAgentMLP``) or GRU policy and the right action
distribution."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from tensordict import TensorDictBase
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn
from torch.distributions import Categorical as CategoricalDist
from torch.nn import functional as F
from torchrl.data import Categorical, Composite, OneHot, Unbounded
from torchrl.envs import EnvBase, InitTracker, TensorDictPrimer, TransformedEnv
from torchrl.modules import MultiAgentMLP, ProbabilisticActor, TanhNormal, recurrent_mode

from marl_vlcm.keys import ACTION, AGENTS, IS_INIT, OBSERVATION, RNN_STATE
from marl_vlcm.nn import activation_class, fp32_outputs


@dataclass
class ActorConfig:
    """Decentralized actor.

    Attributes:
        hidden: hidden layer widths of each agent's MLP.
        activation: ``tanh`` or ``relu``.
        share_params: one network for all agents (parameter sharing).
        agent_id: append a one-hot agent index to each agent's observation.
        orthogonal_init: MAPPO's orthogonal init (output gain 0.01); ``False`` keeps PyTorch's default.
        rnn: a GRU of width ``hidden[-1]`` after the other hidden layers (EPyMARL's RNN agent), so that
            each agent acts on its observation history, not only its current observation (RWARE's agents
            see a 3x3 window). Needs ``share_params``; PPO then trains it on chunks of consecutive steps
            (``algorithm.chunk_length``).
        lr: the actor's own learning rate.
    """

    hidden: list[int] = field(default_factory=lambda: [256, 256])
    activation: str = "tanh"
    share_params: bool = True
    agent_id: bool = False
    orthogonal_init: bool = True
    rnn: bool = False
    lr: float = 5e-4


class AgentIdObservation(nn.Module):
    """Concatenate a one-hot agent index to ``[*B, n, d]`` observations."""

    def __init__(self, n_agents: int) -> None:
        super().__init__()
        self.register_buffer("ids", torch.eye(n_agents))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.cat([obs, self.ids.expand(*obs.shape[:-1], -1)], dim=-1)


class SharedMultiAgentMLP(MultiAgentMLP):
    """``MultiAgentMLP`` whose shared-parameter, decentralized forward runs its layers on its parameters
    directly, rather than swapping the parameter tensordict into an empty copy of the network on every
    call (``TensorDict.to_module``, the largest per-call cost at MAPPO's minibatch sizes). The same
    parameters, state dict, initialisation and outputs; other configurations use the parent's forward."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        layers = list(self._empty_net.children())
        # only Linear layers and parameter-free modules (activations) take the direct path
        direct = self.share_params and not self.centralized and all(
            isinstance(m, nn.Linear) or not any(True for _ in m.parameters()) for m in layers)
        self._direct_layers = [(str(i), m) for i, m in enumerate(layers)] if direct else None

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        if self._direct_layers is None:
            return super().forward(*inputs)
        x = inputs[0] if len(inputs) == 1 else torch.cat(inputs, -1)
        if x.shape[-2] != self.n_agents:
            raise ValueError(f"Multi-agent network expected input with shape[-2]={self.n_agents}, but got {x.shape}")
        params = self.params
        for name, layer in self._direct_layers:
            x = F.linear(x, params[name, "weight"], params[name, "bias"]) if isinstance(layer, nn.Linear) else layer(x)
        return x


def init_multi_agent_mlp(net: MultiAgentMLP, gain: float, out_gain: float) -> None:
    """MAPPO's orthogonal init (``gain`` for hidden layers, ``out_gain`` for the output layer, zero biases),
    written into ``MultiAgentMLP``'s parameter tensordict: its ``nn.Linear`` modules are empty copies the
    parameters are swapped into, so initialising the modules would change nothing."""
    names = [str(i) for i, m in enumerate(net._empty_net.children()) if isinstance(m, nn.Linear)]
    with torch.no_grad():
        for name in names:
            weight = net.params[name, "weight"]
            for agent_weight in (weight.unbind(0) if weight.dim() == 3 else [weight]):  # stacked per agent
                nn.init.orthogonal_(agent_weight, out_gain if name == names[-1] else gain)
            net.params[name, "bias"].zero_()


class RecurrentAgentNet(nn.Module):
    """Per-agent encoder MLP, GRU and linear head, one network for all agents (EPyMARL's RNN agent).

    ``forward(obs [*B, n, d], state [*B, n, h], is_init [*B, 1])`` returns ``(out, next_state)``. Outside
    TorchRL's ``set_recurrent_mode(True)`` a call is one env step (collection, evaluation); inside it, the
    inputs are rollout chunks ``[M, T, ...]`` (the PPO update), each run as a GRU sequence from the
    ``state`` recorded at its first step, zeroed at every ``is_init`` step, as the step-by-step calls did."""

    def __init__(self, n_inputs: int, n_outputs: int, hidden: list[int], activation: type[nn.Module]) -> None:
        super().__init__()
        layers, width = [], n_inputs
        for size in hidden[:-1]:
            layers += [nn.Linear(width, size), activation()]
            width = size
        self.encoder = nn.Sequential(*layers)
        self.hidden_size = hidden[-1]
        self.gru = nn.GRU(width, self.hidden_size, batch_first=True)
        self.head = nn.Linear(self.hidden_size, n_outputs)

    def forward(self, obs: torch.Tensor, state: torch.Tensor,
                is_init: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.encoder(obs)
        if recurrent_mode():
            hidden = self._sequences(x, state, is_init)
        else:
            h0 = state.masked_fill(is_init.unsqueeze(-1), 0.0)
            hidden, _ = self.gru(x.reshape(-1, 1, x.shape[-1]), h0.reshape(1, -1, self.hidden_size))
            hidden = hidden.reshape(*x.shape[:-1], self.hidden_size)
        return self.head(hidden), hidden

    def _sequences(self, x: torch.Tensor, state: torch.Tensor, is_init: torch.Tensor) -> torch.Tensor:
        """GRU outputs ``[M, T, n, h]`` of rollouts ``x [M, T, n, f]``: each row starts from its recorded
        ``state`` and restarts from zero at every later ``is_init`` step."""
        rows, steps, n, width = x.shape
        init = is_init.reshape(rows, steps, 1, 1)
        h = state[:, 0].masked_fill(init[:, 0], 0.0).reshape(1, rows * n, self.hidden_size)
        seq = x.transpose(1, 2).reshape(rows * n, steps, width)  # an agent's steps in a row: one sequence
        if not init[:, 1:].any():  # one GRU call over whole rows
            out, _ = self.gru(seq, h)
        else:  # step by step, zeroing the state where an episode starts
            reset = init.expand(rows, steps, n, 1).transpose(1, 2).reshape(rows * n, steps)
            outs = []
            for t in range(steps):
                if t:
                    h = h.masked_fill(reset[:, t].view(1, -1, 1), 0.0)
                out, h = self.gru(seq[:, t:t + 1], h)
                outs.append(out)
            out = torch.cat(outs, 1)
        return out.reshape(rows, n, steps, self.hidden_size).transpose(1, 2)


class RecurrentActorModule(TensorDictModuleBase):
    """Reads ``OBSERVATION``, ``RNN_STATE`` and ``IS_INIT`` (a missing state is zero, a missing ``is_init``
    false) and writes ``out_key`` and ``("next", *RNN_STATE)``, the state the next step reads."""

    def __init__(self, layers: nn.Module, net: RecurrentAgentNet, out_key) -> None:
        super().__init__()
        self.layers, self.hidden_size, self.net = layers, net.hidden_size, net
        self.in_keys, self.out_keys = [OBSERVATION, RNN_STATE, IS_INIT], [out_key, ("next", *RNN_STATE)]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = self.layers(tensordict.get(OBSERVATION))
        state = tensordict.get(RNN_STATE, None)
        if state is None:
            state = obs.new_zeros(*obs.shape[:-1], self.hidden_size)
        is_init = tensordict.get(IS_INIT, None)
        if is_init is None:
            is_init = torch.zeros(*obs.shape[:-2], 1, dtype=torch.bool, device=obs.device)
        out, next_state = self.net(obs, state, is_init)
        tensordict.set(self.out_keys[0], out)
        tensordict.set(self.out_keys[1], next_state)
        return tensordict


def recurrent_net(actor: nn.Module) -> RecurrentAgentNet | None:
    """The actor's GRU network, or ``None`` for a feed-forward actor."""
    return next((m for m in actor.modules() if isinstance(m, RecurrentAgentNet)), None)


def add_actor_inputs(env: TransformedEnv, actor: nn.Module) -> TransformedEnv:
    """Append to ``env`` what ``actor`` reads beyond the observation: for a recurrent actor, ``is_init``
    (``InitTracker``) and a zero hidden state at every reset (``TensorDictPrimer``), which also carries
    the actor's next state from step to step. A feed-forward actor needs nothing."""
    net = recurrent_net(actor)
    if net is not None:
        n_agents = env.observation_spec[OBSERVATION].shape[-2]
        env.append_transform(InitTracker(init_key=IS_INIT))
        spec = Composite({AGENTS: Composite({RNN_STATE[1]: Unbounded((n_agents, net.hidden_size))},
                                            shape=(n_agents,))})
        env.append_transform(TensorDictPrimer(spec, default_value=0.0, expand_specs=True, reset_key="_reset"))
    return env


def make_actor(cfg: ActorConfig, env: EnvBase) -> ProbabilisticActor:
    """A ``ProbabilisticActor`` writing ``("agents", "action")``: ``Categorical`` for discrete action
    specs, a ``TanhNormal`` squashed into the action bounds for continuous ones. The network's outputs are
    cast to fp32 (:func:`marl_vlcm.nn.fp32_outputs`), so that under the learner's bf16 autocast the
    distribution is still computed in fp32."""
    obs_spec, action_spec = env.observation_spec[OBSERVATION], env.full_action_spec[ACTION]
    n_agents, obs_dim = obs_spec.shape[-2], obs_spec.shape[-1]
    discrete = isinstance(action_spec, (Categorical, OneHot))
    n_out = action_spec.space.n if discrete else 2 * action_spec.shape[-1]
    if cfg.rnn:
        return _recurrent_actor(cfg, n_agents, obs_dim, n_out, action_spec, discrete)
    net = SharedMultiAgentMLP(n_agent_inputs=obs_dim + (n_agents if cfg.agent_id else 0), n_agent_outputs=n_out,
                              n_agents=n_agents, centralized=False, share_params=cfg.share_params,
                              num_cells=list(cfg.hidden), activation_class=activation_class(cfg.activation))
    if cfg.orthogonal_init:
        init_multi_agent_mlp(net, math.sqrt(2), 0.01)  # near-uniform initial policy, as in MAPPO
    layers: list[nn.Module] = [AgentIdObservation(n_agents)] if cfg.agent_id else []
    net.register_forward_hook(fp32_outputs)
    layers.append(net)
    if discrete:
        module = TensorDictModule(nn.Sequential(*layers), in_keys=[OBSERVATION], out_keys=[(AGENTS, "logits")])
        return ProbabilisticActor(module, spec=action_spec, in_keys=[(AGENTS, "logits")], out_keys=[ACTION],
                                  distribution_class=CategoricalDist, return_log_prob=True)
    layers.append(NormalParamExtractor())
    module = TensorDictModule(nn.Sequential(*layers), in_keys=[OBSERVATION],
                              out_keys=[(AGENTS, "loc"), (AGENTS, "scale")])
    return ProbabilisticActor(module, spec=action_spec, in_keys=[(AGENTS, "loc"), (AGENTS, "scale")],
                              out_keys=[ACTION], distribution_class=TanhNormal,
                              distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high},
                              return_log_prob=True)


def _recurrent_actor(cfg: ActorConfig, n_agents: int, obs_dim: int, n_out: int, action_spec,
                     discrete: bool) -> ProbabilisticActor:
    """``make_actor`` for ``cfg.rnn``: a :class:`RecurrentActorModule` before the same distributions."""
    if not cfg.share_params:
        raise ValueError("actor.rnn=true needs actor.share_params=true: the GRU actor is one network for all agents")
    net = RecurrentAgentNet(obs_dim + (n_agents if cfg.agent_id else 0), n_out, list(cfg.hidden),
                            activation_class(cfg.activation))
    if cfg.orthogonal_init:  # as the MAPPO authors' RNN layers: orthogonal weights, zero biases
        for name, param in net.named_parameters():
            if name.rsplit(".", 1)[-1].startswith("bias"):
                nn.init.zeros_(param)
            else:
                gain = 0.01 if name.startswith("head") else 1.0 if name.startswith("gru") else math.sqrt(2)
                nn.init.orthogonal_(param, gain)
    layers = AgentIdObservation(n_agents) if cfg.agent_id else nn.Identity()
    out_key = (AGENTS, "logits") if discrete else (AGENTS, "params")
    net.register_forward_hook(fp32_outputs)
    module = RecurrentActorModule(layers, net, out_key)
    if discrete:
        return ProbabilisticActor(module, spec=action_spec, in_keys=[out_key], out_keys=[ACTION],
                                  distribution_class=CategoricalDist, return_log_prob=True)
    split = TensorDictModule(NormalParamExtractor(), in_keys=[out_key], out_keys=[(AGENTS, "loc"), (AGENTS, "scale")])
    return ProbabilisticActor(TensorDictSequential(module, split), spec=action_spec,
                              in_keys=[(AGENTS, "loc"), (AGENTS, "scale")], out_keys=[ACTION],
                              distribution_class=TanhNormal,
                              distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high},
                              return_log_prob=True)
