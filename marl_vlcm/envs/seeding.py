"""Episode seeds of a batched world env.

A batched env draws a fresh seed for each world it resets, from one generator. Given a list of seeds, the
worlds form as many equal blocks, each with its own generator: one env of ``K x n`` worlds then holds the
envs of ``K`` runs of ``n`` worlds each, every block drawing the seeds its run's env alone would draw (the
worlds' dynamics depend on their episode seed only).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

SEED_LIMIT = 2**31  # episode seeds lie in [0, SEED_LIMIT)

Seed = int | Sequence[int] | None


class EpisodeSeeds:
    """The generators of a batched env's episode seeds: one (``seed`` an int or ``None``: fresh entropy) or
    one per block of worlds (``seed`` a list, its length dividing ``n_worlds``)."""

    def __init__(self, n_worlds: int, seed: Seed = None) -> None:
        self.n_worlds = n_worlds
        self.reseed(seed)

    def reseed(self, seed: Seed) -> None:
        """New generators: from ``seed``, as at construction."""
        seeds = list(seed) if isinstance(seed, Sequence) else [seed]
        if not seeds or self.n_worlds % len(seeds):
            raise ValueError(f"seed={seed!r} is invalid for {self.n_worlds} worlds; valid: an int, None, or a "
                             f"list of seeds whose length divides {self.n_worlds} (one per block of worlds)")
        self.block = self.n_worlds // len(seeds)
        self.generators = [np.random.default_rng(s) for s in seeds]

    def draw(self, mask: np.ndarray) -> np.ndarray:
        """Fresh seeds ``[mask.sum()]`` of the worlds ``mask`` selects, in world order (each block's from its
        own generator)."""
        blocks = mask.reshape(len(self.generators), self.block)
        return np.concatenate([g.integers(SEED_LIMIT, size=int(b.sum())) for g, b in zip(self.generators, blocks)])
