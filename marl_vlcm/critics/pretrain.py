"""``marl-vlcm pretrain critic=<name>``: every critic's pretraining, found through the critic registry.

Each critic registered with a pretrained model (:func:`marl_vlcm.critics.registry.pretrained_names`) is an
option of the ``pretrain`` job's ``critic`` group, whose config is the critic's pretraining recipe, composed at
the top level (``pretrain critic=mlp steps=300 critic.hidden=[64]``; ``critic=vlcm``, the default, keeps the
MA-VLCM's ``model.*``, ``data.*``, ``steps``, ...): the recipe it registers
(``register_critic(..., pretrain=Recipe)``, :class:`~marl_vlcm.critics.pretrained.PretrainRecipe`), or for a
critic that registers none, the generic value fit here (:class:`FitConfig`).

The generic fit trains any :class:`~marl_vlcm.critics.pretrained.PretrainedCritic` that values states (or
clips) on the recorded episodes of :mod:`marl_vlcm.data`: each clip of ``horizon`` steps (causal, previous
actions) is valued at its last step against its Monte-Carlo return ``G_t`` (``target=mc``) or the TD target
``G_t^(H) + gamma^H (1 - rho) Vbar(s_{t+H})`` of an EMA copy ``Vbar`` of the model (``target=td``), by Adam on
the squared error in units of the returns' standard deviation (their mean and std are given to the model first,
:meth:`~marl_vlcm.critics.pretrained.PretrainedCritic.set_value_statistics`).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from marl_vlcm.critics.registry import critic_config_class, pretrain_recipe, pretrained_class, pretrained_names

TARGETS = ("td", "mc")
DEFAULT_CRITIC = "vlcm"  # ``marl-vlcm pretrain`` without ``critic=``


@dataclass
class FitConfig:
    """``marl-vlcm pretrain critic=<name>`` for a critic with a pretrained model and no recipe of its own.

    Attributes:
        critic: the critic's config (the class it is registered with; ``critic.<field>=...``), whose
            pretrained model is built from it.
        data: dataset directories, or split directories holding several.
        target: ``mc`` (Monte-Carlo return) or ``td`` (EMA-bootstrapped ``horizon``-step return).
        gamma: discount of the returns (the checkpoint records it: MAPPO and ``evaluate-critic`` use it).
        horizon: steps per clip, and the TD target's bootstrap offset.
        ema: smoothing of the TD target's model copy.
        steps / batch_size / lr: Adam steps on batches of clips.
        clips_per_episode / shuffle_buffer: clips drawn from each episode per pass, and held for shuffling.
        stats_clips: clips whose returns give the model its value statistics and the loss its scale.
        seed: seeds the initialisation and the clip stream.
        run_dir: the checkpoint goes to ``<run_dir>/checkpoint`` (``evaluate-critic checkpoint=`` that folder).
        overwrite: replace the run in ``run_dir`` (without it, a ``run_dir`` holding a run is refused).
    """

    critic: Any = None
    data: list[str] = field(default_factory=list)
    target: str = "mc"
    gamma: float = 0.99
    horizon: int = 8
    ema: float = 0.99
    steps: int = 200
    batch_size: int = 32
    lr: float = 1e-3
    clips_per_episode: int = 8
    shuffle_buffer: int = 256
    stats_clips: int = 256
    seed: int = 0
    threads: int | None = None
    overwrite: bool = False
    run_dir: str = "runs/pretrain/${critic.name}-seed${seed}"

    def validate(self) -> None:
        """Fail before any work on a value out of range, a critic without a pretrained model or missing data."""
        from marl_vlcm.data import dataset_dirs
        from marl_vlcm.validation import check_interval, check_positive, check_seed

        if self.critic is None or not dataclasses.is_dataclass(self.critic):
            raise ValueError("critic is unset: `marl-vlcm pretrain critic=<name>` names the critic to pretrain")
        expected = critic_config_class(self.critic.name)
        if not isinstance(self.critic, expected):
            raise ValueError(f"critic={self.critic.name}: its config is a {type(self.critic).__name__}, not the "
                             f"{expected.__name__} it is registered with")
        pretrained_class(self.critic.name)
        if self.target not in TARGETS:
            raise ValueError(f"target={self.target!r} is invalid; valid: {', '.join(TARGETS)}")
        check_seed("seed", self.seed)
        check_positive("lr", self.lr, "learning rate")
        for key in ("steps", "batch_size", "horizon", "stats_clips", "clips_per_episode"):
            check_positive(key, getattr(self, key), "int")
        check_interval("gamma", self.gamma, 0.0, 1.0, low_open=True, high_open=False)
        check_interval("ema", self.ema, 0.0, 1.0, low_open=False, high_open=True)
        if not self.data:
            raise ValueError(f"data=[] is invalid: `pretrain critic={self.critic.name}` needs data=[DIR, ...]")
        dataset_dirs(list(self.data))

    def run(self) -> dict[str, Any]:
        """Fit and write ``<run_dir>/checkpoint`` and ``<run_dir>/summary.json``; returns the summary."""
        return fit(self)


def recipe_node(name: str) -> Any:
    """The ``pretrain`` job's config of ``critic=<name>``: the critic's recipe class, or a :class:`FitConfig`
    of its default config."""
    recipe = pretrain_recipe(name)
    return recipe if recipe is not None else FitConfig(critic=critic_config_class(name)())


def register_configs(job: str = "pretrain", default: str = DEFAULT_CRITIC) -> None:
    """Store Hydra's ``job`` config (defaults ``critic=<default>``) and the ``critic`` group of every critic with
    a pretrained model, each composed at the top level."""
    from hydra.core.config_store import ConfigStore

    store = ConfigStore.instance()
    for name in pretrained_names():
        store.store(group="critic", name=name, node=recipe_node(name), package="_global_")
    store.store(name=job, node={"defaults": [{"critic": default}, "_self_"]})


def run(cfg, job: str = "pretrain") -> dict[str, Any]:
    """Check the recipe ``cfg`` and its run directory (as ``marl-vlcm <job>``), then run it."""
    from marl_vlcm.run_dir import check_run_dir

    cfg.validate()
    check_run_dir(job, cfg.run_dir, resume=bool(getattr(cfg, "resume", False)), overwrite=bool(cfg.overwrite))
    return cfg.run()


# -- the generic value fit ----------------------------------------------------------------------------------

def _returns(dataset, count: int):
    import torch

    values = []
    for clip in dataset:
        values.append(float(clip["mc_return"]))
        if len(values) >= count:
            break
    if not values:
        raise ValueError("the training data yield no clip")
    return torch.tensor(values)


def fit(cfg: FitConfig) -> dict[str, Any]:
    """:meth:`FitConfig.run` (module docstring)."""
    import torch

    from marl_vlcm.data import ClipConfig, ClipDataset, collate_clips, dataset_dirs
    from marl_vlcm.io import atomic_path
    from marl_vlcm.metrics import explained_variance, spearman

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    run_dir = Path(cfg.run_dir)
    if cfg.overwrite:  # nothing of the replaced run may pass for this one's
        from marl_vlcm.run_dir import clear_for_overwrite

        clear_for_overwrite("pretrain", run_dir)
    name = cfg.critic.name
    cls = pretrained_class(name)
    torch.manual_seed(cfg.seed)
    model = cls(cfg.critic)
    dirs = dataset_dirs(list(cfg.data))
    clip_cfg = ClipConfig(horizon=cfg.horizon, convention="causal", actions="previous", gamma=cfg.gamma,
                          frames=cls.reads_frames, bootstrap=cfg.target == "td",
                          clips_per_episode=cfg.clips_per_episode, shuffle_buffer=cfg.shuffle_buffer, seed=cfg.seed)
    start = time.perf_counter()
    stats = dataclasses.replace(clip_cfg, frames=False, bootstrap=False, shuffle_buffer=0)
    returns = _returns(ClipDataset(dirs, stats, rank=0, world_size=1), cfg.stats_clips)
    mean, std = float(returns.mean()), max(float(returns.std()) if len(returns) > 1 else 1.0, 1e-3)
    model.set_value_statistics(mean, std)
    target_model = copy.deepcopy(model).requires_grad_(False) if cfg.target == "td" else None
    parameters = [p for p in model.parameters() if p.requires_grad]
    if not parameters:
        raise ValueError(f"critic={name}: its pretrained model {cls.__name__} has no trainable parameter")
    optimizer = torch.optim.Adam(parameters, lr=cfg.lr)
    dataset = ClipDataset(dirs, clip_cfg, rank=0, world_size=1)
    loader = torch.utils.data.DataLoader(dataset, batch_size=cfg.batch_size, collate_fn=collate_clips)
    discount, history, step, epoch, clips = cfg.gamma ** cfg.horizon, [], 0, 0, 0
    model.train()
    while step < cfg.steps:
        dataset.set_epoch(epoch)
        produced = False
        for batch in loader:
            produced = True
            if target_model is None:
                target = batch["mc_return"].float()
            else:
                with torch.no_grad():
                    boot = target_model.value_clips(batch["bootstrap"])["value"]
                target = batch["return_h"].float() + discount * (~batch["terminal"]).float() * boot
            loss = ((model.value_clips(batch)["value"] - target) / std).pow(2).mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            if target_model is not None:
                with torch.no_grad():
                    for ema, param in zip(target_model.parameters(), model.parameters()):
                        ema.lerp_(param, 1.0 - cfg.ema)
            step, clips = step + 1, clips + len(target)
            if step % max(1, cfg.steps // 20) == 0 or step == cfg.steps:
                history.append({"step": step, "loss": loss.detach().item()})
                print(f"pretrain critic={name} step {step}/{cfg.steps} loss {history[-1]['loss']:.4f}", flush=True)
            if step >= cfg.steps:
                break
        if not produced:
            raise ValueError(f"the training data {dirs} yield no batch of clips")
        epoch += 1
    model.eval()
    with torch.no_grad():  # the fit, on clips of the stats' stream: against their Monte-Carlo returns
        batch = collate_clips([c for _, c in zip(range(cfg.stats_clips), ClipDataset(dirs, dataclasses.replace(
            stats, frames=cls.reads_frames), rank=0, world_size=1))])
        pred, truth = model.value_clips(batch)["value"].numpy(), batch["mc_return"].numpy()
    quality = {"ev_mc": explained_variance(pred, truth), "spearman_mc": spearman(pred, truth)}
    training = {"data": dirs, "target": cfg.target, "gamma": cfg.gamma, "horizon": cfg.horizon,
                "convention": "causal", "actions": "previous", "ema": cfg.ema, "steps": step,
                "batch_size": cfg.batch_size, "lr": cfg.lr, "seed": cfg.seed, "clips": clips,
                "return_mean": mean, "return_std": std, **quality}
    model.save_pretrained(run_dir / "checkpoint", card=training)
    summary = {**training, "critic": name, "wall_s": time.perf_counter() - start, "history": history,
               "checkpoint": str(run_dir / "checkpoint"), "config": dataclasses.asdict(cfg)}
    with atomic_path(run_dir / "summary.json") as tmp:
        tmp.write_text(json.dumps(summary, indent=1, default=str))
    print(f"pretrain critic={name}: {step} steps, EV {quality['ev_mc']:.3f}, Spearman {quality['spearman_mc']:.3f} "
          f"against the Monte-Carlo returns; checkpoint {run_dir / 'checkpoint'}")
    return summary
