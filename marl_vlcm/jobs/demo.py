"""`marl-vlcm demo`: roll out each world's scripted expert, save a BEV
video per world and print team returns."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import imageio.v3 as iio
import numpy as np
from tqdm import tqdm

from marl_vlcm.envs import ExpertKnobs, make, make_expert
from marl_vlcm.io import atomic_path


@dataclass
class DemoConfig:
    """Expert rollouts with BEV videos.

    Attributes:
        worlds: registered world names to roll out.
        episodes: episodes per world (the video shows the first).
        max_steps: episode length cap per world (``None`` keeps the world's default).
        resolution: BEV frame size in pixels.
        seed: seed of the first episode; episode k uses ``seed + k``.
        run_dir: where the videos go.
        fps: frames per second of the videos.
    """

    worlds: list[str] = field(default_factory=lambda: ["rware-tiny-2ag", "offroad-3ag"])
    episodes: int = 1
    max_steps: int | None = 200
    resolution: int = 128
    seed: int = 0
    run_dir: str = "runs/demo"
    fps: int = 10


def rollout(world: str, knobs: ExpertKnobs, seed: int, record: bool, **overrides) -> tuple[float, list[np.ndarray]]:
    """One expert episode; returns the undiscounted team return (sum over steps of the mean
    per-agent reward) and the BEV frames when ``record``."""
    env = make(world, **overrides)
    expert = make_expert(env, knobs, seed)
    env.reset(seed=seed)
    expert.reset(seed)
    frames = [env.render()] if record else []
    team_return = 0.0
    while env.agents:
        _, rewards, _, _, _ = env.step(expert.act())
        team_return += float(np.mean(list(rewards.values())))
        if record:
            frames.append(env.render())
    return team_return, frames


def run(cfg: DemoConfig) -> dict[str, list[float]]:
    """Roll out every world; write ``<run_dir>/<world>.gif`` and return the team returns per world."""
    out = Path(cfg.run_dir)
    out.mkdir(parents=True, exist_ok=True)
    overrides = {"resolution": cfg.resolution}
    if cfg.max_steps is not None:
        overrides["max_steps"] = cfg.max_steps
    returns: dict[str, list[float]] = {}
    for world in cfg.worlds:
        start, returns[world] = time.perf_counter(), []
        for k in tqdm(range(cfg.episodes), desc=world, unit="episode"):
            team_return, frames = rollout(world, ExpertKnobs(), cfg.seed + k, record=k == 0, **overrides)
            returns[world].append(team_return)
            if frames:
                with atomic_path(out / f"{world}.gif") as tmp:
                    iio.imwrite(tmp, np.stack(frames), extension=".gif", duration=1000 / cfg.fps, loop=0)
        print(f"{world}: team return {np.mean(returns[world]):.2f} +- {np.std(returns[world]):.2f} "
              f"over {cfg.episodes} episode(s), {time.perf_counter() - start:.1f} s, video {out / (world + '.gif')}")
    return returns


def register_configs() -> None:
    """Store :class:`DemoConfig` as Hydra's ``demo`` config."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name="demo", node=DemoConfig)
