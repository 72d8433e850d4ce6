"""The critic contract.

A critic is a ``TensorDictModuleBase`` that reads the keys it declares in ``in_keys`` and writes
``("agents", "state_value")`` of shape ``[*B, n_agents, 1]``. MAPPO only ever calls
:meth:`Critic.forward` (inside the loss, with gradient) and :meth:`Critic.estimate_values` (once per
collected batch, without gradient, for GAE), so a critic is swapped by config alone. What a critic's
checkpoints hold, its pretrained value model, is :mod:`marl_vlcm.critics.pretrained`'s contract.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from marl_vlcm.keys import STATE_VALUE


class Critic(TensorDictModuleBase):
    """Base of every centralized critic; subclasses set ``in_keys`` and implement ``forward``."""

    out_keys = [STATE_VALUE]

    def check_algorithm(self, algorithm) -> None:
        """Refuse MAPPO settings this critic cannot serve (a ``ValueError`` naming them); most accept all."""

    def minibatch_groups(self, batch: TensorDictBase) -> torch.Tensor | None:
        """``[*B, T]`` group ids of the states of a batch :meth:`estimate_values` has valued, or ``None``.

        A critic whose forward with gradient computes several states at once (the MA-VLCM values a
        whole window of an episode per forward) groups them, and MAPPO's minibatches then take whole
        groups, so that an epoch computes each group once rather than once per minibatch. ``None``
        (most critics): states are drawn independently."""
        return None

    def set_sequence_chunks(self, length: int | None) -> None:
        """MAPPO says once how its minibatches are cut: chunks of ``length`` consecutive steps of each env
        (a recurrent actor), or ``None`` (single states). A critic whose :meth:`minibatch_groups` must then
        be whole chunks adapts its groups to them; most ignore it."""

    def auxiliary_loss(self, minibatch: TensorDictBase) -> torch.Tensor | None:
        """A loss of the critic's own that MAPPO adds to its value loss on each minibatch (which carries
        the critic's ``in_keys`` and ``VALUE_TARGET``), or ``None`` (most critics): e.g. the interval head
        of a head-tuned MA-VLCM, fitted to the value targets as it was to the returns in pretraining."""
        return None

    @torch.no_grad()
    def estimate_values(self, batch: TensorDictBase) -> TensorDictBase:
        """Write ``STATE_VALUE`` at the root and under ``"next"`` of a ``[*B, T]`` rollout, once.

        The default stacks root and next inputs and runs one forward: correct at truncations (the next
        value is that of the true next state, not of the reset state). Heavy critics override this to
        reuse work across the steps of a trajectory.
        """
        inputs = torch.stack([batch.select(*self.in_keys), batch["next"].select(*self.in_keys)]).contiguous()
        values = self(inputs)[STATE_VALUE]
        batch.set(STATE_VALUE, values[0])
        batch.set(("next", *STATE_VALUE), values[1])
        return batch
