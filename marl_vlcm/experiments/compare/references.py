"""The reference returns of a task: the zero-noise scripted expert's and the random policy's (the 1 and the 0
of the normalised score, and the threshold of "frames to 90% of the expert")."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from marl_vlcm.io import atomic_path


def reference_returns(env: str, overrides: dict[str, Any], max_steps: int | None, episodes: int,
                      cache: Path) -> dict[str, float | None]:
    """Mean undiscounted team return (sum over steps of the mean per-agent reward, as MAPPO's
    ``team_return``) of the zero-noise scripted expert and of the random policy, over ``episodes`` seeded
    episodes (seeds 10,000 + k) of the world ``env`` with ``overrides``; ``None`` for a world without a
    scripted expert. Kept in the JSON file ``cache`` (keyed by the arguments)."""
    from marl_vlcm.envs import ExpertKnobs, make, make_expert, names

    if env not in names() or episodes <= 0:
        return {"expert": None, "random": None}
    key = json.dumps([env, overrides, max_steps, episodes], sort_keys=True)
    known = json.loads(cache.read_text()) if cache.is_file() else {}
    if key in known:
        return known[key]
    world = {**overrides, **({} if max_steps is None else {"max_steps": max_steps})}
    out: dict[str, float | None] = {}
    for name, knobs in (("expert", ExpertKnobs()), ("random", ExpertKnobs(epsilon=1.0))):
        returns = []
        for k in range(episodes):
            instance = make(env, **world)
            expert = make_expert(instance, knobs, 10_000 + k)
            instance.reset(seed=10_000 + k)
            expert.reset(10_000 + k)
            total = 0.0
            while instance.agents:
                _, rewards, _, _, _ = instance.step(expert.act())
                total += float(np.mean(list(rewards.values())))
            returns.append(total)
        out[name] = float(np.mean(returns))
    known[key] = out
    with atomic_path(cache) as tmp:
        tmp.write_text(json.dumps(known, indent=1))
    return out
