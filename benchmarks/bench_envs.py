"""Env throughput and BEV render speed, pinned to one core.

- raw ``rware`` (``gym.make("rware-<size>-<n>ag-v2")``) versus our PettingZoo wrapper on the same actions;
- offroad: one world through the PettingZoo API versus 64 worlds batched in one numpy call, agent-steps/s;
- BEV render frames/s at 64, 128 and 384 px for both worlds.

Run: ``.venv/bin/python benchmarks/bench_envs.py`` (writes ``benchmarks/results/envs.json``).
"""

from __future__ import annotations

import os
import time

import gymnasium as gym
import numpy as np
import rware  # noqa: F401  (registers the reference gym ids)

from marl_vlcm.envs import make, make_config
from marl_vlcm.envs.offroad.world import OffroadBatch

from common import best_rate, write_results

STEPS = 3000
REPEATS = 7


def rware_raw_vs_wrapper(world: str, gym_id: str) -> dict:
    """Steps/s of the reference env and of our wrapper replaying the same random actions."""
    n = make_config(world).n_agents
    actions = np.random.default_rng(0).integers(0, 5, size=(STEPS, n))
    raw = gym.make(gym_id, disable_env_checker=True).unwrapped

    def run_raw() -> int:
        raw.reset(seed=0)
        for t in range(STEPS):
            *_, done, _, _ = raw.step(tuple(actions[t]))
            if done:
                raw.reset()
        return STEPS

    env = make(world)
    agents = env.possible_agents

    def run_wrapped() -> int:
        env.reset(seed=0)
        for t in range(STEPS):
            env.step(dict(zip(agents, actions[t])))
            if not env.agents:
                env.reset()
        return STEPS

    # Alternate the two so that machine noise hits both alike; report the median ratio of the pairs.
    pairs = [(best_rate(run_raw, 1), best_rate(run_wrapped, 1)) for _ in range(REPEATS)]
    raw_rate, wrapped_rate = (float(np.median(rates)) for rates in zip(*pairs))
    return {"raw_steps_per_s": raw_rate, "wrapper_steps_per_s": wrapped_rate,
            "wrapper_overhead": float(np.median([raw / wrapped - 1.0 for raw, wrapped in pairs]))}


def offroad_throughput(batch: int) -> dict:
    """Agent-steps/s of one PettingZoo offroad world and of ``batch`` worlds stepped together."""
    env = make("offroad-3ag")
    n, agents = env.n_agents, env.possible_agents
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(STEPS, n, 2)).astype(np.float32)

    def run_single() -> int:
        env.reset(seed=0)
        for t in range(STEPS):
            env.step(dict(zip(agents, actions[t])))
            if not env.agents:
                env.reset()
        return STEPS * n

    worlds = OffroadBatch(make_config("offroad-3ag"), n_worlds=batch)
    batch_steps = STEPS // 10
    batch_actions = rng.uniform(-1, 1, size=(batch_steps, batch, n, 2)).astype(np.float32)

    def run_batched() -> int:
        worlds.reset(seed=0)
        for t in range(batch_steps):
            worlds.step(batch_actions[t])
        return batch_steps * batch * n

    single, batched = best_rate(run_single), best_rate(run_batched)
    return {"single_agent_steps_per_s": single, f"batched{batch}_agent_steps_per_s": batched,
            "batched_speedup": batched / single}


def render_rate(world: str, resolution: int, frames: int = 2000) -> float:
    """BEV frames/s: time ``render()`` only, one frame after each random step."""
    env = make(world, resolution=resolution)
    env.reset(seed=0)
    for i, agent in enumerate(env.possible_agents):
        env.action_space(agent).seed(i)
    spent = 0.0
    for _ in range(frames):
        if not env.agents:
            env.reset()
        env.step({a: env.action_space(a).sample() for a in env.agents})
        start = time.perf_counter()
        env.render()
        spent += time.perf_counter() - start
    return frames / spent


def main() -> None:
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})  # one core
    results: dict = {"rware": {}, "offroad": {}, "render_fps": {}}
    for world in ("rware-tiny-2ag", "rware-tiny-4ag", "rware-small-4ag"):
        results["rware"][world] = r = rware_raw_vs_wrapper(world, world + "-v2")
        print(f"{world}: raw {r['raw_steps_per_s']:.0f} steps/s, wrapper {r['wrapper_steps_per_s']:.0f} "
              f"steps/s, overhead {100 * r['wrapper_overhead']:+.1f}%")
    results["offroad"] = r = offroad_throughput(64)
    print(f"offroad-3ag: single {r['single_agent_steps_per_s']:.0f} agent-steps/s, 64 batched "
          f"{r['batched64_agent_steps_per_s']:.0f} agent-steps/s ({r['batched_speedup']:.1f}x)")
    for world in ("rware-tiny-2ag", "rware-small-4ag", "offroad-3ag"):
        results["render_fps"][world] = {}
        for resolution in (64, 128, 384):
            fps = render_rate(world, resolution)
            results["render_fps"][world][resolution] = fps
            print(f"render {world} @ {resolution}px: {fps:.0f} frames/s")
    print("wrote", write_results("envs", results))


if __name__ == "__main__":
    main()
