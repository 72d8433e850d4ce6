"""Pretraining of the observation-based MLP critic on the MA-VLCM's dataset and targets (``marl-vlcm pretrain
critic=mlp``, or its older name ``marl-vlcm pretrain-mlp``).

The control that separates "pretrained" from "vision-language": the same episodes, team reward, discount
and target as a VLCM (``like=<VLCM checkpoint>`` copies its card's data, ``gamma``, ``horizon`` and
``target``, each unless the command sets it), but a Deep Sets MLP on the agents' observations and the
steps left (no frames, no prompt; ``constraint_code=true`` adds the one-hot code of the world's task
constraint, the structured alternative to stating it in the prompt).
Every step of every episode is one sample (states only, held in memory):

* ``mc``: the Monte-Carlo discounted return ``G_t`` of the recorded episode;
* ``td``: ``G_t^(H) + gamma^H (1 - rho_{t+H}) Vbar(s_{t+H})`` with an EMA copy ``Vbar`` of the critic
  (the VLCM's TD target, on the single state ``t+H`` rather than on the clip ending there).

Loss: mean squared error in normalised units (the targets' mean and std set the value head's shift and
scale, saved with the weights).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from marl_vlcm.critics.checkpoint import read_card
from marl_vlcm.critics.mlp.config import MlpCriticConfig
from marl_vlcm.critics.mlp.model import ObservationValueNet
from marl_vlcm.data import ClipConfig, ClipDataset, dataset_dirs, discounted_returns
from marl_vlcm.envs.info import world_family
from marl_vlcm.io import atomic_path
from marl_vlcm.metrics import explained_variance, spearman

TARGETS = ("td", "mc")
# gamma, horizon and target of a run without like= whose command leaves them unset
DEFAULTS: dict[str, Any] = {"gamma": 0.99, "horizon": 32, "target": "td"}


@dataclass
class MlpPretrainConfig:
    """``marl-vlcm pretrain critic=mlp`` (``marl-vlcm pretrain-mlp``).

    Attributes:
        like: a ``marl-vlcm pretrain`` (MA-VLCM) checkpoint whose card's training data, ``gamma``,
            ``horizon`` and ``target`` this run copies (the control's "same dataset and targets"), each one
            the command leaves unset; one it sets (``like=... gamma=0.95``) is the run's.
        data: dataset directories, or split directories holding several (``[]``: the ``like`` card's).
        target: ``td`` (EMA-bootstrapped ``horizon``-step return) or ``mc`` (Monte-Carlo return).
        gamma / horizon / target: ``None`` (unset): the ``like`` card's, else 0.99 / 32 / ``td``
            (:data:`DEFAULTS`). ``summary.json`` and the checkpoint's training record hold the values that
            ran and ``set_by`` (``command``, ``like`` or ``default``) for each.
        ema: smoothing of the TD target network.
        critic: the architecture (``inputs=observations``; ``hidden`` as the MAPPO presets' critic).
        constraint_code: give the critic the one-hot code of each episode's task constraint (over every
            Offroad constraint name, ``none`` included): the control that knows the constraint without words.
        steps / batch_size / lr: Adam steps on minibatches of states.
        seed: seeds the initialisation and the minibatches.
        run_dir: the checkpoint goes to ``<run_dir>/checkpoint`` (``critic.checkpoint=`` that directory,
            ``evaluate-critic checkpoint=`` too).
        overwrite: replace the run in ``run_dir`` (without it, a ``run_dir`` holding a run is refused).
    """

    like: str | None = None
    data: list[str] = field(default_factory=list)
    target: str | None = None
    gamma: float | None = None
    horizon: int | None = None
    ema: float = 0.99
    critic: MlpCriticConfig = field(default_factory=lambda: MlpCriticConfig(inputs="observations", hidden=[128, 128]))
    constraint_code: bool = False
    steps: int = 750  # the budget `marl-vlcm pretrain-budget critic=mlp` chooses
    batch_size: int = 256
    lr: float = 1e-3
    seed: int = 0
    threads: int | None = None
    overwrite: bool = False
    run_dir: str = "runs/pretrain-mlp/seed${seed}"

    def __post_init__(self) -> None:
        if self.target is not None and self.target not in TARGETS:
            raise ValueError(f"target={self.target!r} is invalid; valid: {', '.join(TARGETS)}")
        if self.critic.inputs != "observations":
            raise ValueError(f"critic.inputs={self.critic.inputs!r} is invalid for pretrain-mlp: the dataset holds "
                             "the agents' observations, not the env's state; use critic.inputs=observations")
        for key in ("steps", "batch_size", "horizon"):
            if getattr(self, key) is not None and getattr(self, key) < 1:
                raise ValueError(f"{key}={getattr(self, key)} is invalid: expected an integer >= 1")

    def validate(self) -> None:
        """Fail before any work on a value out of range, missing data or a ``like`` that is not a checkpoint (the
        run directory is checked by the CLI and by the ``pretrain`` job)."""
        from marl_vlcm.validation import check_interval, check_positive, check_seed

        check_seed("seed", self.seed)
        check_positive("lr", self.lr, "learning rate")
        if self.gamma is not None:  # None: the like card's (checked when it was trained) or the default
            check_interval("gamma", self.gamma, 0.0, 1.0, low_open=True, high_open=False)
        check_interval("ema", self.ema, 0.0, 1.0, low_open=False, high_open=True)
        resolve(self)

    def run(self) -> dict[str, Any]:
        """Pretrain and write ``<run_dir>/checkpoint`` and ``<run_dir>/summary.json``; returns the summary."""
        return run(self)


def resolve(cfg: MlpPretrainConfig) -> dict[str, Any]:
    """Data directories, gamma, horizon and target of the run, and ``set_by`` (key -> ``command``, ``like`` or
    ``default``): a value the command sets wins, the ``like`` card's fills the others, else :data:`DEFAULTS`."""
    card = read_card(cfg.like) if cfg.like is not None else None
    if card is None and not cfg.data:
        raise ValueError("pretrain-mlp needs data=[DIR, ...] or like=<VLCM checkpoint> (whose data it copies)")
    given = {"data": list(cfg.data) or None, "gamma": cfg.gamma, "horizon": cfg.horizon, "target": cfg.target}
    liked = {} if card is None else {"data": list(card["data"]["train"]), "gamma": float(card["gamma"]),
                                     "horizon": int(card["horizon"]), "target": str(card.get("target", "td"))}
    setting: dict[str, Any] = {}
    set_by: dict[str, str] = {}
    for key, value in given.items():
        if value is not None:
            setting[key], set_by[key] = value, "command"
        elif key in liked:
            setting[key], set_by[key] = liked[key], "like"
        else:
            setting[key], set_by[key] = DEFAULTS[key], "default"
    setting.update(data=dataset_dirs(list(setting["data"])), gamma=float(setting["gamma"]),
                   horizon=int(setting["horizon"]), target=str(setting["target"]))
    # the keys the command sets to another value than the like card's (the control then differs from the VLCM)
    differ = {k: {"like": liked[k], "command": given[k]} for k in given
              if set_by[k] == "command" and k in liked and liked[k] != given[k]}
    return {**setting, "set_by": set_by, "differs_from_like": differ}


@dataclass
class StepTable:
    """Every step of the episodes of one (world family, team size): raw features and targets."""

    family: int
    features: torch.Tensor  # [N, n, in_dim]
    mc: torch.Tensor  # [N]
    return_h: torch.Tensor  # [N]
    next_row: torch.Tensor  # [N] row of s_{t+H}, -1 when the episode is over by then


def step_tables(net: ObservationValueNet, dirs: list[str], gamma: float, horizon: int) -> list[StepTable]:
    """The dataset's steps, grouped by (family, team size)."""
    groups: dict[tuple[int, int], dict[str, list]] = {}
    dataset = ClipDataset(dirs, ClipConfig(frames=False, bootstrap=False, shuffle_buffer=0))
    for _, episode in dataset.episodes():
        family = net.family_index(world_family(episode.meta["world"]))
        agents = episode.mask.any(-1)
        obs = torch.from_numpy(episode.obs[:, agents])
        steps, limit = episode.steps, int(episode.meta["world_config"]["max_steps"])
        times = np.arange(steps)
        mc = discounted_returns(episode.team_rewards(), gamma)
        group = groups.setdefault((family, int(agents.sum())), {"features": [], "mc": [], "return_h": [], "next": [],
                                                                "rows": 0})
        after = np.minimum(times + horizon, steps)
        constraint = episode.meta["world_config"].get("constraint", "none") if net.constraints else None
        group["features"].append(net.features(obs, family, torch.from_numpy(np.maximum(limit - times, 0)),
                                              constraint))
        group["mc"].append(mc[:steps])
        group["return_h"].append(mc[:steps] - gamma ** horizon * mc[after])
        group["next"].append(np.where(times + horizon < steps, group["rows"] + times + horizon, -1))
        group["rows"] += steps
    if not groups:
        raise ValueError(f"no episodes in {dirs}")
    return [StepTable(family, torch.cat(g["features"]), torch.from_numpy(np.concatenate(g["mc"])).float(),
                      torch.from_numpy(np.concatenate(g["return_h"])).float(),
                      torch.from_numpy(np.concatenate(g["next"])).long())
            for (family, _), g in sorted(groups.items())]


def set_statistics(net: ObservationValueNet, tables: list[StepTable]) -> None:
    """Per-family feature mean/std and the value head's shift/scale (the Monte-Carlo returns' mean/std)."""
    for family in {t.family for t in tables}:
        x = torch.cat([t.features.reshape(-1, net.in_dim) for t in tables if t.family == family])
        std = x.std(0)
        net.feature_mean[family] = x.mean(0)
        net.feature_std[family] = torch.where(std > 1e-6, std, torch.ones_like(std))
    returns = torch.cat([t.mc for t in tables])
    net.value_shift.fill_(float(returns.mean()))
    net.value_scale.fill_(max(float(returns.std()) if len(returns) > 1 else 1.0, 1e-6))


def fit_quality(net: ObservationValueNet, tables: list[StepTable]) -> dict[str, float]:
    """Explained variance and Spearman of the critic's values against the Monte-Carlo returns."""
    with torch.no_grad():
        pred = torch.cat([net(t.features, t.family) for t in tables]).numpy()
    truth = torch.cat([t.mc for t in tables]).numpy()
    return {"ev_mc": explained_variance(pred, truth), "spearman_mc": spearman(pred, truth)}


def run(cfg: MlpPretrainConfig) -> dict[str, Any]:
    """Pretrain and write ``<run_dir>/checkpoint`` and ``<run_dir>/summary.json``; returns the summary."""
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    setting = resolve(cfg)
    if cfg.overwrite:  # nothing of the replaced run may pass for this one's
        from marl_vlcm.run_dir import clear_for_overwrite

        clear_for_overwrite("pretrain-mlp", cfg.run_dir)
    for key, values in setting["differs_from_like"].items():
        print(f"pretrain-mlp: {key}={values['command']} as the command sets it (the like checkpoint's: "
              f"{values['like']})", flush=True)
    torch.manual_seed(cfg.seed)
    generator = torch.Generator().manual_seed(cfg.seed)
    critic = cfg.critic
    if cfg.constraint_code:
        from marl_vlcm.envs.offroad.constraints import CONSTRAINT_NAMES

        critic = dataclasses.replace(critic, constraints=list(CONSTRAINT_NAMES))
    net = ObservationValueNet(critic)
    start = time.perf_counter()
    tables = step_tables(net, setting["data"], setting["gamma"], setting["horizon"])
    set_statistics(net, tables)
    target_net = copy.deepcopy(net).requires_grad_(False)
    optimizer = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    sizes = torch.tensor([len(t.mc) for t in tables], dtype=torch.float)
    discount, history = setting["gamma"] ** setting["horizon"], []
    for step in range(1, cfg.steps + 1):
        table = tables[int(torch.multinomial(sizes, 1, generator=generator))]
        rows = torch.randint(len(table.mc), (cfg.batch_size,), generator=generator)
        if setting["target"] == "mc":
            target = table.mc[rows]
        else:
            following = table.next_row[rows]
            with torch.no_grad():
                bootstrap = target_net(table.features[following.clamp(min=0)], table.family)
            target = table.return_h[rows] + discount * (following >= 0).float() * bootstrap
        pred = net(table.features[rows], table.family)
        loss = ((pred - target) / net.value_scale).pow(2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        with torch.no_grad():
            for ema, param in zip(target_net.parameters(), net.parameters()):
                ema.lerp_(param, 1.0 - cfg.ema)
        if step % max(1, cfg.steps // 20) == 0 or step == cfg.steps:
            history.append({"step": step, "loss": loss.detach().item()})
            print(f"pretrain-mlp step {step}/{cfg.steps} loss {history[-1]['loss']:.4f}", flush=True)
    run_dir = Path(cfg.run_dir)
    quality = fit_quality(net, tables)
    training = {**setting, "like": cfg.like, "constraint_code": cfg.constraint_code, "steps": cfg.steps,
                "batch_size": cfg.batch_size, "lr": cfg.lr,
                "ema": cfg.ema, "seed": cfg.seed, "states": int(sizes.sum()), **quality}
    net.save_pretrained(run_dir / "checkpoint", card=training)
    summary = {**training, "wall_s": time.perf_counter() - start, "history": history, "config": asdict(cfg)}
    with atomic_path(run_dir / "summary.json") as tmp:
        tmp.write_text(json.dumps(summary, indent=1, default=str))
    print(f"pretrain-mlp: {summary['states']} states, EV {quality['ev_mc']:.3f}, Spearman {quality['spearman_mc']:.3f} "
          f"against the Monte-Carlo returns; checkpoint {run_dir / 'checkpoint'}")
    return summary
