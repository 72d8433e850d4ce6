"""MAPPO (Yu et al. 2022) from TorchRL parts: ``MAPPOLoss``, ``MultiAgentGAE`` and ``PopArtValueNorm``.

The critic is any :class:`marl_vlcm.critics.base.Critic`; this module never asks which. Values for
GAE come from one ``critic.estimate_values`` call per batch, without gradient; the loss then
recomputes values with gradient only on the minibatches it trains on. A critic that computes groups
of states together (``critic.minibatch_groups``) gets minibatches made of whole groups; a recurrent
actor gets minibatches of rollout chunks, run as sequences (TorchRL's ``set_recurrent_mode``).

Mixed precision is a context of the learner, not a property of the networks: with ``autocast`` set, each
PPO step runs under ``torch.autocast`` (matmuls in bf16; master weights, gradients and Adam state fp32);
the actor's network returns fp32 (:func:`marl_vlcm.nn.fp32_outputs`) and a forward hook casts the critic's
values to fp32, so that distributions, values and losses are computed in full precision. No module is
wrapped, so the learner's state keys are the same in every precision. Rollouts, evaluation and the critic's
batch valuation run outside the context, in fp32.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.modules import PopArtValueNorm, ProbabilisticActor, set_recurrent_mode
from torchrl.objectives.multiagent import MAPPOLoss
from torchrl.objectives.value import MultiAgentGAE

from marl_vlcm.algorithms.actor import recurrent_net
from marl_vlcm.critics.base import Critic
from marl_vlcm.keys import ACTION, ADVANTAGE, AGENTS, DONE, REWARD, STATE_VALUE, TERMINATED, VALUE_TARGET


@dataclass
class MappoConfig:
    """MAPPO hyperparameters; defaults follow Yu et al. (2022).

    Attributes:
        gamma: discount.
        lmbda: GAE lambda.
        clip_epsilon: PPO ratio clip.
        entropy_coef: entropy bonus weight.
        critic_coef: value-loss weight.
        loss_critic_type: ``smooth_l1`` (Huber) or ``l2``.
        value_norm: normalise value targets and predictions by running statistics (PopArt-style).
        clip_value: clip the value update like the ratio (``clip_epsilon``).
        epochs: passes over each batch.
        minibatches: minibatches per pass; must divide ``frames_per_batch``.
        max_grad_norm: gradient-norm clip, applied to actor and critic separately (as in MAPPO).
        adam_eps: Adam epsilon.
        normalize_advantage: standardise advantages per minibatch.
        chunk_length: for a recurrent actor, minibatches are made of chunks of this many consecutive steps
            of a rollout, each run from the hidden state recorded at its first step (MAPPO's
            ``data_chunk_length``); it must divide the steps per env of a batch.
    """

    gamma: float = 0.99
    lmbda: float = 0.95
    clip_epsilon: float = 0.2
    entropy_coef: float = 0.01
    critic_coef: float = 1.0
    loss_critic_type: str = "smooth_l1"
    value_norm: bool = True
    clip_value: bool = False
    epochs: int = 5
    minibatches: int = 4
    max_grad_norm: float = 10.0
    adam_eps: float = 1e-5
    normalize_advantage: bool = True
    chunk_length: int = 10


def minibatch_indices(size: int, minibatches: int, generator: torch.Generator,
                      groups: torch.Tensor | None = None) -> list[torch.Tensor]:
    """One epoch's minibatches over ``size`` states: a random partition into ``minibatches`` parts, of
    states, or of whole ``groups`` (``[size]`` ids) when given (parts then differ in size by at most
    the largest group)."""
    if groups is None:
        return list(torch.randperm(size, generator=generator).tensor_split(minibatches))
    ids, inverse = torch.unique(groups.reshape(-1), return_inverse=True)
    if len(ids) < minibatches:
        raise ValueError(f"{len(ids)} critic groups cannot make {minibatches} minibatches; lower "
                         f"algorithm.minibatches or raise frames_per_batch")
    rank = torch.empty(len(ids), dtype=torch.long)
    rank[torch.randperm(len(ids), generator=generator)] = torch.arange(len(ids))
    order = torch.sort(rank[inverse], stable=True).indices  # states, group after shuffled group
    sizes = torch.bincount(rank[inverse], minlength=len(ids))
    ends = torch.cumsum(sizes, 0)
    # cut after the group whose end is nearest each ideal boundary
    cuts = [int(ends[(ends - size * k / minibatches).abs().argmin()]) for k in range(1, minibatches)]
    return [part for part in torch.tensor_split(order, cuts) if len(part)]


class Mappo(torch.nn.Module):
    """Loss, advantage estimator, value normaliser and optimiser of one MAPPO learner.

    Args:
        cfg: hyperparameters.
        actor: decentralized policy writing ``("agents", "action")`` and its log-probability.
        critic: centralized critic writing ``("agents", "state_value")``.
        actor_lr, critic_lr: learning rates of the two parameter groups.
        autocast: ``torch.bfloat16`` to run the PPO steps in mixed precision (``None``: fp32).
        device_type: ``cpu`` or ``cuda``, for ``torch.autocast``.
    """

    def __init__(self, cfg: MappoConfig, actor: ProbabilisticActor, critic: Critic, actor_lr: float,
                 critic_lr: float, autocast: torch.dtype | None = None, device_type: str = "cpu") -> None:
        super().__init__()
        self.cfg, self.actor, self.critic = cfg, actor, critic
        self.autocast, self.device_type = autocast, device_type
        if autocast is not None:  # a hook, not a wrapper: the critic and its state keys stay as they are
            critic.register_forward_hook(_values_to_fp32)
        self.sequences = recurrent_net(actor) is not None  # minibatches of rollout chunks
        critic.set_sequence_chunks(cfg.chunk_length if self.sequences else None)
        self.value_norm = PopArtValueNorm(shape=1) if cfg.value_norm else None
        # functional=False: the loss calls the actor and critic with their own parameters, rather than
        # swapping functional copies of them into the modules on every minibatch (same tensors, same math)
        self.loss = MAPPOLoss(actor, critic, value_norm=self.value_norm, clip_epsilon=cfg.clip_epsilon,
                              entropy_coeff=cfg.entropy_coef, entropy_bonus=cfg.entropy_coef > 0,
                              critic_coeff=cfg.critic_coef,
                              loss_critic_type=cfg.loss_critic_type, clip_value=cfg.clip_value,
                              normalize_advantage=cfg.normalize_advantage, functional=False)
        self.loss.set_keys(reward=REWARD, action=ACTION, value=STATE_VALUE, done=DONE, terminated=TERMINATED,
                           sample_log_prob=(AGENTS, "action_log_prob"))
        self.gae = MultiAgentGAE(gamma=cfg.gamma, lmbda=cfg.lmbda, value_network=None, average_gae=False)
        self.gae.set_keys(reward=REWARD, value=STATE_VALUE, done=DONE, terminated=TERMINATED)
        groups = [{"params": list(actor.parameters()), "lr": actor_lr}]
        critic_params = [p for p in critic.parameters() if p.requires_grad]
        if critic_params:
            groups.append({"params": critic_params, "lr": critic_lr})
        # fused: one kernel per parameter for Adam's whole update, rather than ~10 elementwise ops
        self.optimizer = torch.optim.Adam(groups, eps=cfg.adam_eps, fused=True)
        # The loss holds the actor and critic again (or, functional, views of their parameters: the same
        # tensors): leave them out of checkpoints, which hold each tensor once (a frozen VLCM backbone not at
        # all), so that checkpoints of either kind load into the other.
        self._register_state_dict_hook(Mappo._drop_loss_views)
        self.register_load_state_dict_post_hook(Mappo._allow_missing_loss_views)

    LOSS_VIEWS = ("loss.actor_network_params.", "loss.critic_network_params.", "loss.actor_network.",
                  "loss.critic_network.")

    @staticmethod
    def _drop_loss_views(module, state_dict, prefix, local_metadata) -> None:
        for key in [k for k in state_dict if k.startswith(tuple(prefix + v for v in Mappo.LOSS_VIEWS))]:
            del state_dict[key]

    @staticmethod
    def _allow_missing_loss_views(module, incompatible) -> None:
        incompatible.missing_keys[:] = [k for k in incompatible.missing_keys
                                        if not any(v in k for v in Mappo.LOSS_VIEWS)]

    @torch.no_grad()
    def advantages(self, batch: TensorDictBase) -> TensorDictBase:
        """Values (one critic call per batch), then GAE advantages and value targets, in place."""
        self.critic.estimate_values(batch)
        return self.gae(batch)

    METRICS = ("loss_objective", "loss_critic", "loss_critic_auxiliary", "loss_entropy", "entropy",
               "explained_variance")

    def update(self, batch: TensorDictBase, generator: torch.Generator) -> dict[str, float]:
        """``epochs`` passes of ``minibatches`` PPO steps over a ``[*B, T]`` batch that
        :meth:`advantages` has processed; returns the mean of each loss metric."""
        flat, groups = self.training_view(batch)
        with set_recurrent_mode(self.sequences):
            stats = [self._step(minibatch) for _ in range(self.cfg.epochs)
                     for minibatch in self.minibatches(flat, generator, groups)]
        return self.mean_metrics(stats)

    def training_view(self, batch: TensorDictBase) -> tuple[TensorDictBase, torch.Tensor | None]:
        """The batch with only what the loss reads (indexing the full rollout costs more), flattened to
        ``[N]`` states, or for a recurrent actor to ``[N / chunk_length, chunk_length]`` chunks of
        consecutive steps; and the critic's minibatch groups (per state or per chunk)."""
        keys = [k for k in self.loss.in_keys if not (isinstance(k, tuple) and k[0] == "next")]
        view = batch.select(*keys, ADVANTAGE, VALUE_TARGET, STATE_VALUE)
        groups = self.critic.minibatch_groups(batch)
        if not self.sequences:
            return view.reshape(-1), groups
        length = self.cfg.chunk_length
        if batch.shape[-1] % length:
            raise ValueError(f"algorithm.chunk_length={length} does not divide the {batch.shape[-1]} steps per env "
                             "of a batch")
        return view.reshape(-1, length), None if groups is None else groups.reshape(-1, length)[:, 0]

    def minibatches(self, flat: TensorDictBase, generator: torch.Generator,
                    groups: torch.Tensor | None = None) -> list[TensorDictBase]:
        """One epoch's minibatches (:func:`minibatch_indices` over ``flat``'s first dim): one gather of the
        whole shuffled batch, then contiguous views of it, rather than a gather per minibatch."""
        parts = minibatch_indices(flat.shape[0], self.cfg.minibatches, generator, groups)
        return list(flat[torch.cat(parts)].split([len(part) for part in parts]))

    def mixed_precision(self) -> contextlib.AbstractContextManager:
        """The context the PPO steps' forward passes run in: bf16 autocast, or nothing in fp32."""
        if self.autocast is None:
            return contextlib.nullcontext()
        return torch.autocast(self.device_type, dtype=self.autocast)

    def _step(self, minibatch: TensorDictBase) -> torch.Tensor:
        """One PPO step on ``minibatch``; its metrics as one tensor (read once per update, not per step)."""
        with self.mixed_precision():
            out = self.loss(minibatch)
            auxiliary = self.critic.auxiliary_loss(minibatch)
        if auxiliary is not None:
            out.set("loss_critic_auxiliary", auxiliary.float())
        total = sum(out[key] for key in out.keys() if key.startswith("loss_"))
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        norms = self.clip_gradients()
        self.optimizer.step()
        return self.step_metrics(out, norms)

    def clip_gradients(self) -> list[torch.Tensor]:
        """Clip the actor's and the critic's gradient norms separately (as in MAPPO); their norms before."""
        return [torch.nn.utils.clip_grad_norm_(group["params"], self.cfg.max_grad_norm)
                for group in self.optimizer.param_groups]

    def step_metrics(self, out: TensorDictBase, norms: list[torch.Tensor]) -> dict[str, torch.Tensor]:
        """The loss metrics and gradient norms of one step, as detached tensors."""
        metrics = {key: out[key].detach().mean() for key in self.METRICS if key in out.keys()}
        metrics.update(zip(("actor_grad_norm", "critic_grad_norm"), (norm.detach() for norm in norms)))
        return metrics

    @staticmethod
    def mean_metrics(stats: list[dict[str, torch.Tensor]]) -> dict[str, float]:
        """Mean over the steps of each metric, read out of the tensors in one go."""
        keys = list(stats[0])
        means = torch.stack([torch.stack([step[key] for key in keys]) for step in stats]).double().mean(0)
        return dict(zip(keys, means.tolist()))


def _values_to_fp32(critic: TensorDictModuleBase, args, output: TensorDictBase) -> TensorDictBase:
    """Forward hook: the values a critic wrote under autocast cast to fp32, for the value loss."""
    output.set(STATE_VALUE, output.get(STATE_VALUE).float())
    return output
