"""Task constraints of the offroad world: extra reward terms stated only in the prompt.

Each constraint is a named variant of one *kind* (``avoid_rough``, ``keep_out``, ``stay_close``) with a
prompt clause and a reward term. Nothing a robot observes (observations, state, planner hint, frames)
depends on the constraint: only the reward does, and the prompt says how. Every step the world computes
the term of *every* constraint, so a recorded trajectory's return under any prompt of its family is exact
(:func:`constraint_terms`); the world's reward adds the term of its own constraint to the base reward.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from marl_vlcm.envs.base import number_word

ROUGH_MULTIPLIER = 5.0  # under "avoid_rough" the traversability cost weighs this many times the usual
KEEP_OUT_PENALTY = 1.0  # per second a driving robot spends in the forbidden half of the map
STAY_CLOSE_M = 10.0  # a driving robot farther than this from every other robot ...
STAY_CLOSE_PENALTY = 1.0  # ... is penalised this much per second
SIDES = ("north", "south", "east", "west")  # north is +y, east is +x (the map's compass, as in the prompt)


@dataclass(frozen=True)
class Constraint:
    """One constraint: its name, its kind and the clause the prompt states it with (after the joiner)."""

    name: str
    kind: str
    clause: str


_ALL = [Constraint("none", "none", "staying on highly traversable ground."),
        Constraint("avoid_rough", "avoid_rough",
                   f"keeping off rough, low-traversability ground, which is penalised "
                   f"{number_word(int(ROUGH_MULTIPLIER))} times more heavily than usual.")]
_ALL += [Constraint(f"keep_out_{side}", "keep_out",
                    f"staying out of the {side}ern half of the map, where every second a robot spends is "
                    "penalised.") for side in SIDES]
_ALL.append(Constraint("stay_close", "stay_close",
                       f"staying within {number_word(int(STAY_CLOSE_M))} metres of another robot: a robot "
                       "farther than that from all the others is penalised every second."))
CONSTRAINTS: dict[str, Constraint] = {c.name: c for c in _ALL}
CONSTRAINT_NAMES = tuple(CONSTRAINTS)  # "none" first
CONSTRAINT_KINDS = tuple(dict.fromkeys(c.kind for c in _ALL))
TERM_NAMES = CONSTRAINT_NAMES[1:]  # the constraints with a reward term ("none" has none)


def check_constraint(name: str) -> Constraint:
    """The constraint called ``name``; a ``ValueError`` lists the valid names otherwise."""
    if name not in CONSTRAINTS:
        raise ValueError(f"constraint={name!r} is invalid: valid choices: {', '.join(CONSTRAINT_NAMES)}")
    return CONSTRAINTS[name]


def keep_out_mask(points: np.ndarray, side: str, extent: float) -> np.ndarray:
    """Whether metric ``(..., 2)`` ``(x, y)`` points lie in the ``side`` half of an ``extent``-metre map."""
    axis, upper = {"north": (1, True), "south": (1, False), "east": (0, True), "west": (0, False)}[side]
    coordinate = points[..., axis]
    return coordinate >= extent / 2 if upper else coordinate < extent / 2


def isolated(positions: np.ndarray, distance: float = STAY_CLOSE_M) -> np.ndarray:
    """``(B, n)``: whether each robot is farther than ``distance`` from every other robot (never with one)."""
    n = positions.shape[-2]
    if n < 2:
        return np.zeros(positions.shape[:-1], bool)
    gap = np.linalg.norm(positions[..., :, None, :] - positions[..., None, :, :], axis=-1)
    gap[..., np.arange(n), np.arange(n)] = np.inf
    return gap.min(-1) > distance


def constraint_terms(positions: np.ndarray, traversability: np.ndarray, active: np.ndarray,
                     traversability_weight: float, dt: float, extent: float) -> dict[str, np.ndarray]:
    """The ``(B, n)`` reward term of every constraint of :data:`TERM_NAMES` after one step.

    Args:
        positions: ``(B, n, 2)`` positions after the step.
        traversability: ``(B, n)`` traversability of the cells under them.
        active: ``(B, n)`` robots that drove this step (not parked on a goal, episode not over): only they
            are penalised, so a parked robot never pays for where its goal lies.
        traversability_weight, dt, extent: the world's settings.
    """
    per_second = dt * active
    terms = {"avoid_rough": -(ROUGH_MULTIPLIER - 1.0) * traversability_weight * (1.0 - traversability) * per_second}
    for side in SIDES:
        terms[f"keep_out_{side}"] = -KEEP_OUT_PENALTY * keep_out_mask(positions, side, extent) * per_second
    terms["stay_close"] = -STAY_CLOSE_PENALTY * isolated(positions) * per_second
    return terms


def constraint_of_prompt(prompt: str) -> str | None:
    """The constraint an offroad prompt states (by its clause), ``None`` when it states none of them (e.g.
    an empty prompt)."""
    found = [c.name for c in _ALL if c.clause in prompt]
    return found[0] if len(found) == 1 else None


def clause(name: str) -> str:
    """The prompt clause of constraint ``name``."""
    return check_constraint(name).clause
