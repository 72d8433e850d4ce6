"""Several MAPPO runs in one process: each run's random stream, and the runs' actors and learners stacked.

Runs of different seeds share a process by stacking: their networks' parameters are stacked along a first
dim of size ``K`` and run under ``torch.vmap`` (tensordict's ensemble pattern:
``TensorDict.from_modules(..., as_module=True)``), and their envs are blocks of one batched env
(:mod:`marl_vlcm.envs.seeding`). What draws random numbers stays per run: :class:`SeedStreams` keeps each
run's state of torch's global generator and swaps it in around whatever that run draws, so that each run
draws the numbers it would draw alone.
"""

from __future__ import annotations

import contextlib
import copy
from collections.abc import Iterator, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.modules import ProbabilisticActor

from marl_vlcm.algorithms.mappo import Mappo
from marl_vlcm.critics.base import Critic


class SeedStreams:
    """Each run's state of torch's global random generator. ``run(k)`` runs a block on run ``k``'s stream (its
    state swapped in, then kept for its next draw) and leaves the caller's stream as it was."""

    def __init__(self, states: Sequence[torch.Tensor]) -> None:
        self.states = [state.clone() for state in states]

    @classmethod
    def of_seeds(cls, seeds: Sequence[int]) -> SeedStreams:
        """The streams ``torch.manual_seed(seed)`` starts, one per seed."""
        outer = torch.get_rng_state()
        states = []
        for seed in seeds:
            torch.manual_seed(seed)
            states.append(torch.get_rng_state())
        torch.set_rng_state(outer)
        return cls(states)

    def __len__(self) -> int:
        return len(self.states)

    @contextlib.contextmanager
    def run(self, k: int) -> Iterator[None]:
        outer = torch.get_rng_state()
        torch.set_rng_state(self.states[k])
        try:
            yield
        finally:
            self.states[k] = torch.get_rng_state()
            torch.set_rng_state(outer)


def stacked_parameters(modules: Sequence[torch.nn.Module]) -> TensorDict:
    """The parameters and buffers of ``modules`` (one architecture) stacked along a first dim, as module
    parameters (``TensorDictParams``) that an optimizer can train."""
    return TensorDict.from_modules(*modules, as_module=True)


class StackedActor(TensorDictModuleBase):
    """``K`` actors of one architecture acting for a batch of ``K`` equal blocks, block ``k`` for run ``k``
    (``params``: their networks' stacked parameters, by default stacked from ``actors``).

    The actors' networks run as one, vmapped over their stacked parameters; each block's actions are then
    drawn from its distribution on its run's stream (:class:`SeedStreams`), so that every run's actions are
    the ones its actor alone draws from that stream.
    """

    def __init__(self, actors: Sequence[ProbabilisticActor], streams: SeedStreams,
                 params: TensorDictBase | None = None) -> None:
        super().__init__()
        if len(actors) != len(streams):
            raise ValueError(f"{len(actors)} actors and {len(streams)} random streams; valid: one stream per actor")
        self.network, self.distribution = actors[0].module[0], actors[0].module[1]
        # the networks' parameters stacked, or stacked ones given (a stacked learner's, trained in place)
        self.params = stacked_parameters([actor.module[0] for actor in actors]) if params is None else params
        self.streams = streams
        self.in_keys, self.out_keys = list(actors[0].in_keys), list(actors[0].out_keys)

    def _network(self, params: TensorDictBase, inputs: TensorDictBase) -> TensorDictBase:
        with params.to_module(self.network):
            return self.network(inputs)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        runs = len(self.streams)
        if tensordict.shape[0] % runs:
            raise ValueError(f"a batch of {tensordict.shape[0]} cannot be split into {runs} runs' blocks")
        blocks = tensordict.select(*self.network.in_keys).reshape(runs, -1, *tensordict.shape[1:])
        # detached: acting needs no gradient, and a detached copy is not part of a stacked learner's locked
        # parameters, which to_module could not restore
        blocks = torch.vmap(self._network, (0, 0))(self.params.detach(), blocks)
        drawn = []
        for k in range(runs):
            with self.streams.run(k):
                drawn.append(self.distribution(blocks[k].clone(False)))
        out = torch.stack(drawn).reshape(tensordict.shape)
        return tensordict.update(out.select(*self.out_keys, *self.network.out_keys))


class StackedMappo:
    """The MAPPO updates of ``K`` learners of one architecture and config, as one.

    Their loss modules' parameters and buffers (the actor, the critic, PopArt's statistics) are stacked and
    TorchRL's ``MAPPOLoss`` runs vmapped over them; each learner keeps its own minibatch order (its
    generator), its own gradient-norm clipping (per learner and per network, as :meth:`Mappo.clip_gradients`)
    and its own Adam state (Adam is elementwise, so one optimizer over the stacked parameters updates each
    learner as its own would). :meth:`sync` copies each learner's slice back into its modules, so that
    evaluation and checkpoints see each learner as a run of its own.
    """

    def __init__(self, learners: Sequence[Mappo]) -> None:
        first = learners[0]
        if first.sequences:
            raise ValueError("stacked learners need a feed-forward actor (actor.rnn=false)")
        distribution = first.actor.module[-1].distribution_class
        if first.cfg.entropy_coef > 0 and distribution is not torch.distributions.Categorical:
            raise ValueError(f"algorithm.entropy_coef={first.cfg.entropy_coef} with {distribution.__name__} "
                             "actions: the entropy is then a Monte-Carlo estimate, whose noise stacked learners would "
                             "draw for all runs at once; valid: algorithm.entropy_coef=0 or discrete actions")
        if type(first.critic).minibatch_groups is not Critic.minibatch_groups:
            raise ValueError(f"stacked learners need a critic that values states one by one; "
                             f"{type(first.critic).__name__} values groups of states")
        self.learners, self.cfg = list(learners), first.cfg
        self.loss = copy.deepcopy(first.loss)  # the template the stacked parameters run in
        self.loss.reduction = "none"  # reduced per learner below: a vmapped scalar cannot be squeezed
        # TorchRL checks that an analytic entropy is finite in Python control flow, which vmap cannot run; a
        # categorical's entropy from finite logits is finite, so the stacked loss takes it as it is
        self.loss._get_entropy = _analytic_entropy
        self.params = stacked_parameters([learner.loss for learner in learners])
        # the optimizer's groups hold the stacked parameters in the order of one learner's, so that a slice of
        # its state is that learner's optimizer state (:meth:`write_optimizer_state`)
        names = {id(p): tuple(name.split(".")) for name, p in first.loss.named_parameters()}
        self.groups = [[self.params.get(names[id(p)]) for p in group["params"]]
                       for group in first.optimizer.param_groups]
        self.optimizer = torch.optim.Adam([{"params": g, "lr": group["lr"]} for g, group
                                           in zip(self.groups, first.optimizer.param_groups)],
                                          eps=self.cfg.adam_eps, fused=True)

    def _losses(self, params: TensorDictBase, minibatch: TensorDictBase) -> TensorDictBase:
        with params.to_module(self.loss):
            out = self.loss(minibatch)
            auxiliary = self.loss.critic_network.auxiliary_loss(minibatch)
        metrics = {key: out[key].mean() for key in out.keys() if key.startswith("loss_")}
        if auxiliary is not None:
            metrics["loss_critic_auxiliary"] = auxiliary.float()
        metrics.update({key: out[key].detach().mean() for key in Mappo.METRICS
                        if key in out.keys() and key not in metrics})
        return TensorDict(metrics, [])

    def update(self, batches: Sequence[TensorDictBase],
               generators: Sequence[torch.Generator]) -> list[dict[str, float]]:
        """Each learner's :meth:`Mappo.update` on its batch with its generator, as one; per learner, the mean
        of each loss metric."""
        learners = self.learners
        flats = [learner.training_view(batch)[0] for learner, batch in zip(learners, batches)]
        stats = []
        for _ in range(self.cfg.epochs):
            parts = [learner.minibatches(flat, generator) for learner, flat, generator
                     in zip(learners, flats, generators)]
            for minibatch in zip(*parts):
                stats.append(self._step(torch.stack(minibatch)))
        return [Mappo.mean_metrics([{key: value[k] for key, value in step.items()} for step in stats])
                for k in range(len(learners))]

    def _step(self, minibatches: TensorDictBase) -> dict[str, torch.Tensor]:
        with self.learners[0].mixed_precision():
            out = torch.vmap(self._losses, (0, 0), randomness="error")(self.params, minibatches)
        total = sum(out[key] for key in out.keys() if key.startswith("loss_")).sum()
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        norms = self.clip_gradients()
        self.optimizer.step()
        metrics = {key: out[key].detach() for key in Mappo.METRICS if key in out.keys()}
        metrics.update(zip(("actor_grad_norm", "critic_grad_norm"), norms))
        return metrics

    def clip_gradients(self) -> list[torch.Tensor]:
        """Each learner's actor and critic gradient norms clipped separately, as ``clip_grad_norm_`` does for
        one learner; the norms ``[K]`` before."""
        norms = []
        for group in self.groups:
            grads = [p.grad for p in group if p.grad is not None]
            norm = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g.flatten(1), dim=1)
                                                         for g in grads]), dim=0)
            scale = (self.cfg.max_grad_norm / (norm + 1e-6)).clamp(max=1.0)
            for g in grads:
                g.mul_(scale.view(-1, *(1,) * (g.dim() - 1)))
            norms.append(norm.detach())
        return norms

    def actor_parameters(self) -> TensorDictBase:
        """The stacked parameters of the actors' networks (what :class:`StackedActor` runs on)."""
        return self.params["actor_network", "module", "0"]

    def load_optimizer_states(self, states: Sequence[dict]) -> None:
        """Stack the learners' optimizer states (``state_dict()`` s, all at one step; empty: fresh) into the
        stacked optimizer's."""
        if not any(state["state"] for state in states):
            return
        steps = {float(state["state"][0]["step"]) for state in states if state["state"]}
        if len(steps) != 1 or not all(state["state"] for state in states):
            raise ValueError(f"stacked learners must resume from one optimizer step; got steps {sorted(steps)}")
        flat = [p for group in self.groups for p in group]
        for i, param in enumerate(flat):
            first = states[0]["state"][i]
            self.optimizer.state[param] = {"step": first["step"].clone(),
                                           **{key: torch.stack([state["state"][i][key] for state in states])
                                              for key in ("exp_avg", "exp_avg_sq")}}

    def write_optimizer_state(self, k: int, optimizer: torch.optim.Optimizer) -> None:
        """Learner ``k``'s slice of the stacked optimizer state, as ``optimizer``'s (the learner's own, whose
        parameters are in the same order), so that its checkpoint holds it as a run alone would."""
        for stacked, group in zip(self.groups, optimizer.param_groups):
            for param, own in zip(stacked, group["params"]):
                state = self.optimizer.state.get(param)
                if state:
                    optimizer.state[own] = {"step": state["step"].clone(),
                                            **{key: state[key][k].clone() for key in ("exp_avg", "exp_avg_sq")}}

    @torch.no_grad()
    def sync(self) -> None:
        """Copy each learner's slice of the stacked parameters and buffers into its own modules."""
        for k, learner in enumerate(self.learners):
            TensorDict.from_module(learner.loss).update_(self.params[k].detach())


def _analytic_entropy(dist: torch.distributions.Distribution, adv_shape: torch.Size) -> torch.Tensor:
    """``PPOLoss._get_entropy`` of a distribution with a closed-form entropy, without its finiteness check."""
    return dist.entropy().unsqueeze(-1)
