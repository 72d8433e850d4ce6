"""Typed configs of ``marl-vlcm train`` (the single source of truth; yaml presets only override them)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from omegaconf import MISSING

from marl_vlcm.algorithms.actor import ActorConfig
from marl_vlcm.algorithms.mappo import MappoConfig
from marl_vlcm.metrics_logger import LoggerConfig


@dataclass
class EnvConfig:
    """The training world.

    Attributes:
        name: a registered world or ``vmas/<task>`` (selected with ``env=<name>``).
        num_envs: parallel copies per collector worker.
        max_steps: episode step limit (``None``: the world's default).
        team_reward: train on the mean reward over agents (the paper's team reward).
        backend: ``batched`` (all copies in one numpy call) or ``reference`` (one PettingZoo world per copy,
            for rware-* the ``rware`` package itself); VMAS is always batched.
        planner_hint: Offroad worlds: observe the global planner's cost-to-go hint (``None``: the world's
            default, on); ``env.planner_hint=false`` trains actors without it.
        overrides: further world overrides, e.g. ``+env.overrides.n_agents=4`` (VMAS: scenario kwargs).
    """

    name: str = MISSING
    num_envs: int = 16
    max_steps: int | None = None
    team_reward: bool = True
    backend: str = "batched"
    planner_hint: bool | None = None
    overrides: dict[str, Any] = field(default_factory=dict)

    def world_overrides(self) -> dict[str, Any]:
        """``overrides`` plus ``max_steps`` and ``planner_hint`` when set: what the world builder receives."""
        given = {"max_steps": self.max_steps, "planner_hint": self.planner_hint}
        return {**self.overrides, **{k: v for k, v in given.items() if v is not None}}


@dataclass
class CollectorConfig:
    """Rollout collection (see :mod:`marl_vlcm.algorithms.collectors`). ``backend=local``: ``workers > 1``
    collects in that many processes (``MultiSyncCollector``); exact resume needs ``workers=1``, where every
    batch starts from envs reset with a seed derived from the run seed and the iteration. ``backend=ray``:
    ``nodes`` remote collectors (TorchRL's ``RayCollector``, ``cpus_per_node`` CPUs each) on the Ray cluster
    at ``ray_address`` (``auto``: the running one; ``None``: start a local one). ``threads``: torch threads
    while collecting in this process (env steps and the policy on a few envs are tiny ops that one thread
    runs fastest; ``None``: unchanged)."""

    workers: int = 1
    threads: int | None = 1
    backend: str = "local"
    nodes: int = 1
    cpus_per_node: float = 1.0
    ray_address: str | None = None


@dataclass
class EvalConfig:
    """Deterministic-policy evaluation every ``every_frames`` (0: only at the end), with a BEV video;
    ``episodes=0`` turns evaluation off. ``sampled``: also evaluate the sampled policy (actions drawn from
    the distributions, as in training) on the same episode seeds, logged as ``eval_sampled/*``."""

    every_frames: int = 0
    episodes: int = 4
    video: bool = True
    sampled: bool = False


@dataclass
class TrainConfig:
    """``marl-vlcm train``: MAPPO with the critic that ``critic=<name>`` selects.

    Attributes:
        seed: seeds torch, the envs and the minibatch order.
        seeds: train these seeds at once, in one process (:class:`marl_vlcm.jobs.train.StackedTrainer`), each
            seed's run as the run of ``seed=<it>`` would be, in its own folder (``run_dir`` with that seed);
            ``None``: the one run of ``seed``.
        total_frames: env frames to train on (a frame is one env step of one env copy).
        frames_per_batch: frames per MAPPO iteration; divisible by ``env.num_envs * collector.workers``
            and by ``algorithm.minibatches``.
        run_dir: where logs, checkpoints, plots and the resolved config go.
        device: torch device of the learner.
        threads: torch intra-op threads on CPU (``None``: torch's default).
        precision: ``fp32`` (the default: the same figures on every CPU), or the opt-ins ``bf16`` (the PPO
            steps under bf16 autocast; weights, gradients, distributions and losses stay fp32; its figures
            differ slightly between CPUs) and ``auto`` (bf16 where the device runs it natively: a GPU with
            bf16, a CPU with AVX512-BF16 or AMX; fp32 elsewhere). On a CPU that emulates bf16, ``bf16`` runs
            several times slower than fp32 and logs a warning with the measured ratio. Checkpoints have the
            same layout in every precision.
        checkpoint_every: iterations between checkpoints (a final one is always written).
        keep_checkpoints: also keep every checkpoint as ``checkpoints/frames_<frames>.pt`` (policies at
            several stages of training, for the dataset's levels).
        resume: continue from ``<run_dir>/checkpoint.pt``.
        overwrite: replace the run in ``run_dir`` (its checkpoints, summary and logs are removed first);
            without ``resume`` or ``overwrite`` a ``run_dir`` holding a run is refused.
    """

    defaults: list[Any] = field(default_factory=lambda: [
        "_self_", {"env": "offroad-3ag"}, {"critic": "mlp"}, {"preset": None}])
    env: EnvConfig = MISSING
    critic: Any = MISSING
    actor: ActorConfig = field(default_factory=ActorConfig)
    algorithm: MappoConfig = field(default_factory=MappoConfig)
    collector: CollectorConfig = field(default_factory=CollectorConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    seed: int = 0
    seeds: list[int] | None = None
    total_frames: int = 300_000
    frames_per_batch: int = 6_400
    run_dir: str = "runs/train/${env.name}/${critic.name}/seed${seed}"
    device: str = "cpu"
    threads: int | None = None
    precision: str = "fp32"
    checkpoint_every: int = 5
    keep_checkpoints: bool = False
    resume: bool = False
    overwrite: bool = False


def register_configs() -> None:
    """Register the train config and its groups (``env``, ``critic``) with Hydra's ConfigStore."""
    from hydra.core.config_store import ConfigStore

    from marl_vlcm.critics.registry import critic_names, critic_option
    from marl_vlcm.envs.torchrl_env import train_env_names

    store = ConfigStore.instance()
    store.store(name="train", node=TrainConfig)
    for name in train_env_names():
        group, _, option = f"env/{name}".rpartition("/")
        store.store(group=group, name=option, node=EnvConfig(name=name), package="env")
    for name in critic_names():  # a critic's own settings of MAPPO come with it (critic=vlcm: value_norm=false)
        store.store(group="critic", name=name, **critic_option(name))
