"""The MA-VLCM as MAPPO's critic on this CPU: valuation throughput and the cost of a MAPPO iteration.

1. Throughput at H=32 on one ``offroad-3ag`` rollout (8 envs x 64 steps, BEV 64 px): states valued per
   second by ``VlcmCritic.estimate_values`` (each frame through the vision tower once, one causal forward
   per window of 32 states) against the naive way (``naive_values``: one forward per state on its own
   window, frames through the vision tower every time), in one run.
2. Overhead: ``marl-vlcm train`` iterations on ``offroad-3ag`` with ``critic=mlp`` and with
   ``critic=vlcm critic.mode=frozen`` (tiny backbone) at equal frames, alternating run by run, with the time
   split into collection (of which rendering, measured on a separate rollout), critic and actor update.
   ``--before SRC`` adds VLCM runs of another checkout of the package (``SRC`` holds its ``marl_vlcm``) to
   the same alternation, for a before/after in one run.
   ``--preset offroad`` measures at the ``preset=offroad`` settings (128 envs, 19,200 frames per iteration,
   5 x 8 minibatches) that the critic grid uses, instead of 16 envs and 3,200 frames.
   Every figure records the load average (``os.getloadavg``) before and after it.

3. ``--modes``: the MAPPO iteration of each VLCM critic mode (``frozen``, ``head``, LoRA in the top LM
   layer, LoRA in every layer) over the MLP critic's, at ``preset=offroad`` (``offroad-3ag``) and at
   ``preset=rware`` (``rware-tiny-2ag``, GRU actor, chunks of 10 steps): the trainers are built side by side
   in this process on one thread and their iterations alternate, MLP first, one of each per pair (the first
   round a warm-up, left out), ``--pairs`` pairs; each iteration is split into parts (collection; the
   valuation's vision tower, graph module, language model and rest; the update's critic forward and rest),
   and the wall-clock of a 614,400-frame Offroad run per mode is extrapolated from its iterations. Then the
   frozen valuation's switches (``critic.frame_batch``,
   ``critic.attn_implementation``), each on its own against the defaults, on one collected batch of the
   preset (``estimate_values`` alternating, with the largest value difference to the defaults).
   ``--quick``: tiny batches and one pair, to check that it runs end to end.

Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_vlcm_critic.py --threads 1 [--checkpoint DIR]
[--before SRC] [--preset offroad]`` (writes ``benchmarks/results/vlcm_critic[_<preset>].json``);
``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_vlcm_critic.py --modes [--pairs 3] [--checkpoint DIR]
[--quick]`` (writes ``benchmarks/results/vlcm_critic_modes[_quick].json``).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from marl_vlcm.critics import make_critic
from marl_vlcm.critics.vlcm.config import VlcmCriticConfig, VlcmModelConfig
from marl_vlcm.envs.torchrl_env import make_train_env, world_info

from common import write_results

ROOT = Path(__file__).resolve().parents[1]
WORLD = "offroad-3ag"
# the iteration settings of each measured setup (``--preset``)
# (``preset=offroad`` itself sets the MLP critic's widths, which critic=vlcm has not: its other settings are
# spelled out)
OFFROAD = ["algorithm.gamma=0.99", "algorithm.lmbda=0.95", "algorithm.entropy_coef=0.0", "algorithm.epochs=5",
           "algorithm.minibatches=8", "actor.hidden=[128,128]", "actor.lr=5e-4"]
SETUPS = {"bench": {"envs": 16, "frames": 3200, "overrides": [], "mlp": []},
          "offroad": {"envs": 128, "frames": 19200, "overrides": OFFROAD, "mlp": ["critic.hidden=[128,128]",
                                                                                   "critic.lr=1e-3"]}}


def load() -> list[float]:
    """The 1, 5 and 15 minute load averages (the machine is shared: every figure carries them)."""
    return [round(x, 2) for x in os.getloadavg()]


def throughput(checkpoint: str | None, envs: int, steps: int) -> dict:
    env = make_train_env(WORLD, envs, seed=0, bev_resolution=64)
    critic = make_critic(VlcmCriticConfig(checkpoint=checkpoint, horizon=32), world_info(env, WORLD))
    rollout = env.rollout(steps, break_when_any_done=False)
    states = envs * steps
    start = time.perf_counter()
    critic.estimate_values(rollout)
    cached_s = time.perf_counter() - start
    start = time.perf_counter()
    with torch.no_grad():
        naive = critic.naive_values(rollout)
    naive_s = time.perf_counter() - start
    error = float((naive - rollout["vlcm", "value"]).abs().max())
    return {"states": states, "cached_states_per_s": states / cached_s, "naive_states_per_s": states / naive_s,
            "ratio": naive_s / cached_s, "max_abs_difference": error}


def render_cost(envs: int, steps: int) -> dict:
    """Seconds per collected frame of an offroad rollout with and without BEV frames (random actions)."""
    out = {}
    for bev in (None, 64):
        env = make_train_env(WORLD, envs, seed=0, bev_resolution=bev)
        env.rollout(4, break_when_any_done=False)
        start = time.perf_counter()
        env.rollout(steps, break_when_any_done=False)
        out["with_bev" if bev else "without_bev"] = (time.perf_counter() - start) / (envs * steps)
    out["render_s_per_frame"] = out["with_bev"] - out["without_bev"]
    return out


def train_split(run_dir: Path, critic: list[str], iterations: int, envs: int, frames: int, threads: int | None,
                extra: list[str], source: str | None = None) -> dict:
    """Mean per-iteration seconds of collection, critic and training, from the run's CSV logs (the
    run directory starts empty: the CSV logger appends to the files of an earlier run). ``source``: run
    the package found there (another checkout) instead of this one."""
    shutil.rmtree(run_dir, ignore_errors=True)
    args = [sys.executable, "-m", "marl_vlcm.cli", "train", f"env={WORLD}", f"run_dir={run_dir}",
            f"total_frames={iterations * frames}", f"frames_per_batch={frames}", f"env.num_envs={envs}",
            "logger.wandb=false", "eval.episodes=0", "eval.every_frames=0", "checkpoint_every=1000", *extra,
            "algorithm.value_norm=false", *critic] + ([f"threads={threads}"] if threads else [])
    env = {**os.environ, "PYTHONPATH": str(source or ROOT)}
    before = load()
    subprocess.run(args, cwd=source or ROOT, check=True, capture_output=True, env=env)  # ``-m`` reads the cwd first
    split = {}
    for key in ("collection_s", "critic_s", "training_s", "iteration_s"):
        with open(run_dir / "csv" / "scalars" / "time" / f"{key}.csv") as handle:
            values = [float(row[1]) for row in csv.reader(handle)]
        split[key] = float(np.mean(values[1:] if len(values) > 1 else values))  # first iteration warms up
    split["load_before"], split["load_after"] = before, load()
    return split


def alternate_iterations(critics: dict[str, list[str]], iterations: int, envs: int, frames: int,
                         overrides: list[str], run_dir: Path) -> dict:
    """Per-iteration seconds of ``marl-vlcm train`` trainers built side by side in this process, one per
    critic, whose iterations alternate (one of each, then again): on a shared machine neighbours in time see
    the same load. The first iteration of each is a warm-up and is left out."""
    from hydra import compose, initialize_config_module
    from omegaconf import OmegaConf

    from marl_vlcm.cli import _register
    from marl_vlcm.jobs import train

    _register(train)
    trainers = {}
    for name, critic in critics.items():
        shutil.rmtree(run_dir / name, ignore_errors=True)
        with initialize_config_module("marl_vlcm.conf", version_base="1.3"):
            cfg = compose("train", [f"env={WORLD}", f"run_dir={run_dir / name}", f"frames_per_batch={frames}",
                                    f"env.num_envs={envs}", "logger.wandb=false", "eval.episodes=0", *overrides,
                                    "algorithm.value_norm=false", *critic])
        trainers[name] = train.Trainer(OmegaConf.to_object(cfg))
    out: dict[str, list[dict]] = {name: [] for name in critics}
    for i in range(iterations + 1):
        for name, trainer in trainers.items():
            before = load()
            metrics = trainer._iteration()
            if i:
                out[name].append({k.split("/")[1]: metrics[k] for k in ("time/collection_s", "time/critic_s",
                                                                         "time/training_s", "time/iteration_s")}
                                 | {"load_before": before, "load_after": load()})
    return out


# --modes: the critics compared at each preset (overrides after the preset's own)
MODES = {"mlp": ["critic=mlp", "critic.hidden=[128,128]"],
         "vlcm_frozen": ["critic=vlcm", "critic.mode=frozen"],
         "vlcm_head": ["critic=vlcm", "critic.mode=head"],
         "vlcm_lora_top1": ["critic=vlcm", "critic.mode=lora", "critic.lora_layers=1"],
         "vlcm_lora_all": ["critic=vlcm", "critic.mode=lora"]}
# the presets' MAPPO settings spelled out (``preset=...`` also sets the MLP critic's widths, which critic=vlcm
# has not); ``quick``: a few hundred frames, to check the script end to end
MODE_PRESETS = {
    "offroad": {"world": "offroad-3ag", "envs": 128, "frames": 19200, "mlp_lr": "1e-3", "overrides": OFFROAD},
    "rware": {"world": "rware-tiny-2ag", "envs": 32, "frames": 16000, "mlp_lr": "5e-4", "overrides": [
        "algorithm.gamma=0.99", "algorithm.lmbda=0.95", "algorithm.clip_epsilon=0.2", "algorithm.entropy_coef=0.01",
        "algorithm.epochs=4", "algorithm.minibatches=4", "algorithm.chunk_length=10", "actor.hidden=[128,128]",
        "actor.activation=tanh", "actor.rnn=true", "actor.share_params=true", "actor.agent_id=true", "actor.lr=5e-4"]},
}
QUICK = {"offroad": {"envs": 4, "frames": 160, "overrides": ["env.max_steps=30", "algorithm.epochs=2",
                                                             "algorithm.minibatches=2"]},
         "rware": {"envs": 4, "frames": 80, "overrides": ["env.max_steps=30", "algorithm.epochs=2",
                                                          "algorithm.minibatches=2"]}}
RUN_FRAMES = 614_400  # one Offroad run of the comparison
# the frozen valuation's switches, each on its own against the defaults
VALUATION_VARIANTS = {"default": {}, "frame_batch=64": {"frame_batch": 64}, "frame_batch=1024": {"frame_batch": 1024},
                      "attn_implementation=eager": {"attn_implementation": "eager"}}


class PartTimer:
    """Seconds spent in named methods of objects (instance attributes wrapping them), by part; a method
    called with gradient (the update) is counted apart from the same one without (the valuation)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    def wrap(self, obj, name: str, part: str) -> None:
        import functools

        inner = getattr(obj, name)

        @functools.wraps(inner)
        def timed(*args, **kwargs):
            start = time.perf_counter()
            try:
                return inner(*args, **kwargs)
            finally:
                key = f"{'update' if torch.is_grad_enabled() else 'valuation'}: {part}"
                self.seconds[key] = self.seconds.get(key, 0.0) + time.perf_counter() - start

        setattr(obj, name, timed)

    def take(self) -> dict[str, float]:
        out, self.seconds = self.seconds, {}
        return out


def time_parts(trainer, timer: PartTimer) -> None:
    """Wrap the parts of ``trainer``'s critic that an iteration's profile splits out."""
    critic = getattr(trainer.critic, "critic", trainer.critic)  # under AutocastCritic
    timer.wrap(critic, "forward", "critic forward")
    model = getattr(critic, "model", None)
    if model is None:  # the MLP critic: its forward is the whole of it
        return
    timer.wrap(model, "visual_features", "vision tower (preprocessing, tower, projector, pooling)")
    if model.graph is not None:
        timer.wrap(model.graph, "forward", "graph module")
    timer.wrap(model.backbone, "hidden_states_at", "language model")
    timer.wrap(model.backbone, "hidden_states_from", "language model")


def model_flags(backbone: str | None, model: list[str]) -> list[str]:
    """The ``critic.model.*`` overrides of an untrained VLCM: its backbone and ``--model`` settings."""
    return [f"critic.model.backbone={backbone or 'tiny'}", *(f"critic.model.{kv}" for kv in model)]


def model_settings(model: list[str]) -> dict:
    """``--model key=value ...`` as :class:`VlcmModelConfig` fields."""
    import yaml

    return {k: yaml.safe_load(v) for k, v in (kv.split("=", 1) for kv in model)}


def mode_trainers(preset: str, checkpoint: str | None, threads: int, quick: bool, run_dir: Path,
                  names: list[str], backbone: str | None = None, model: list[str] = ()) -> tuple[dict, dict]:
    """The trainers of every mode at ``preset`` (built in this process) and the setup they share."""
    from hydra import compose, initialize_config_module
    from omegaconf import OmegaConf

    from marl_vlcm.cli import _register
    from marl_vlcm.jobs import train

    _register(train)
    setup = {**MODE_PRESETS[preset], **(QUICK[preset] if quick else {})}
    overrides = MODE_PRESETS[preset]["overrides"] + (QUICK[preset]["overrides"] if quick else [])
    trainers = {}
    for name, critic in ((n, MODES[n]) for n in names):
        extra = [f"critic.lr={setup['mlp_lr']}"] if name == "mlp" else (
            [f"critic.checkpoint={checkpoint}"] if checkpoint else model_flags(backbone, list(model)))
        shutil.rmtree(run_dir / name, ignore_errors=True)
        with initialize_config_module("marl_vlcm.conf", version_base="1.3"):
            cfg = compose("train", [f"env={setup['world']}", f"run_dir={run_dir / name}",
                                    f"frames_per_batch={setup['frames']}", f"env.num_envs={setup['envs']}",
                                    f"total_frames={setup['frames'] * 100}",  # a whole number of iterations
                                    "logger.wandb=false", "eval.episodes=0", f"threads={threads}", *overrides,
                                    "algorithm.value_norm=false", *critic, *extra])
        trainers[name] = train.Trainer(OmegaConf.to_object(cfg))
    return trainers, {"world": setup["world"], "num_envs": setup["envs"], "frames_per_iteration": setup["frames"],
                      "overrides": overrides}


def compare_modes(preset: str, pairs: int, checkpoint: str | None, threads: int, quick: bool,
                  names: list[str], backbone: str | None = None, model: list[str] = ()) -> dict:
    """Per-iteration seconds of each mode's trainer and their pair ratios over the MLP's (module docstring)."""
    trainers, setup = mode_trainers(preset, checkpoint, threads, quick, ROOT / "runs" / "bench_vlcm_critic" / preset,
                                    names, backbone, model)
    timer = PartTimer()
    for trainer in trainers.values():
        time_parts(trainer, timer)
    runs: dict[str, list[dict]] = {name: [] for name in trainers}
    for i in range(pairs + 1):  # round 0 warms up
        for name, trainer in trainers.items():
            before = load()
            timer.take()
            metrics = trainer._iteration()
            parts = timer.take()
            if i:
                row = {k.split("/")[1]: metrics[k] for k in ("time/collection_s", "time/critic_s",
                                                              "time/training_s", "time/iteration_s")}
                row["parts"] = parts | {
                    "valuation: rest": metrics["time/critic_s"] - sum(v for k, v in parts.items()
                                                                      if k.startswith("valuation")),
                    "update: rest (actor, backward, optimiser)": metrics["time/training_s"] - sum(
                        v for k, v in parts.items() if k.startswith("update"))}
                runs[name].append(row | {"load_before": before, "load_after": load()})
            print(preset, i, name, f"{metrics['time/iteration_s']:.2f} s", flush=True)
    keys = ("collection_s", "critic_s", "training_s", "iteration_s")
    mean = {name: {k: float(np.mean([r[k] for r in rows])) for k in keys} for name, rows in runs.items()}
    for name, rows in runs.items():
        parts = sorted({p for r in rows for p in r["parts"]})
        mean[name]["parts"] = {p: float(np.mean([r["parts"].get(p, 0.0) for r in rows])) for p in parts}
        mean[name]["run_614k_frames_h"] = mean[name]["iteration_s"] * RUN_FRAMES / setup["frames_per_iteration"] / 3600
    ratios = {name: [r["iteration_s"] / m["iteration_s"] for r, m in zip(rows, runs["mlp"])]
              for name, rows in runs.items() if name != "mlp"}
    return {**setup, "pairs": pairs, "runs": runs, "mean": mean, "pair_ratios": ratios,
            "ratio_over_mlp": {name: mean[name]["iteration_s"] / mean["mlp"]["iteration_s"] for name in ratios}}


def valuation_variants(preset: str, pairs: int, checkpoint: str | None, quick: bool,
                       backbone: str | None = None, model_overrides: list[str] = ()) -> dict:
    """``estimate_values`` seconds of the frozen critic with each of :data:`VALUATION_VARIANTS`, on one batch
    of the preset's size (random actions), alternating, and each one's largest value difference to the
    defaults'."""
    setup = {**MODE_PRESETS[preset], **(QUICK[preset] if quick else {})}
    world, envs, steps = setup["world"], setup["envs"], setup["frames"] // setup["envs"]
    env = make_train_env(world, envs, seed=0, bev_resolution=64)
    critics = {}
    for name, fields in VALUATION_VARIANTS.items():
        torch.manual_seed(0)
        model = VlcmModelConfig(backbone=backbone or "tiny", **model_settings(list(model_overrides)))
        critics[name] = make_critic(VlcmCriticConfig(checkpoint=checkpoint, model=model, **fields),
                                    world_info(env, world))
    torch.manual_seed(0)
    batch = env.rollout(steps, break_when_any_done=False)
    seconds: dict[str, list[float]] = {name: [] for name in critics}
    values = {}
    for i in range(pairs + 1):
        for name, critic in critics.items():
            start = time.perf_counter()
            valued = critic.estimate_values(batch.clone())
            if i:
                seconds[name].append(time.perf_counter() - start)
            values[name] = valued["agents", "state_value"]
    return {"world": world, "states": envs * steps, "seconds": seconds,
            "mean_s": {name: float(np.mean(v)) for name, v in seconds.items()},
            "max_abs_difference": {name: float((v - values["default"]).abs().max()) for name, v in values.items()}}


def full_runs(names: list[str], backbone: str, threads: int, run_root: Path, model: list[str] = ()) -> dict:
    """One ``marl-vlcm train`` run of :data:`RUN_FRAMES` Offroad frames per mode at ``preset=offroad``'s
    MAPPO settings (no evaluation), each a subprocess on ``threads`` threads, one after the other: its
    wall-clock (the run's own ``wall_s``, and the subprocess's) and the load average around it."""
    setup = MODE_PRESETS["offroad"]
    out = {}
    for name in names:
        run_dir = run_root / name
        shutil.rmtree(run_dir, ignore_errors=True)
        extra = [f"critic.lr={setup['mlp_lr']}"] if name == "mlp" else model_flags(backbone, list(model))
        args = [sys.executable, "-m", "marl_vlcm.cli", "train", f"env={setup['world']}", f"run_dir={run_dir}",
                f"total_frames={RUN_FRAMES}", f"frames_per_batch={setup['frames']}", f"env.num_envs={setup['envs']}",
                "logger.wandb=false", "eval.episodes=0", f"threads={threads}", *setup["overrides"],
                "algorithm.value_norm=false", *MODES[name], *extra]
        before, start = load(), time.perf_counter()
        subprocess.run(args, cwd=ROOT, check=True, capture_output=True,
                       env={**os.environ, "OMP_NUM_THREADS": str(threads)})
        wall = time.perf_counter() - start
        summary = json.loads((run_dir / "summary.json").read_text())
        out[name] = {"frames": summary["frames"], "run_wall_s": summary.get("wall_s"), "process_wall_s": wall,
                     "hours": wall / 3600, "load_before": before, "load_after": load(), "command": args[2:]}
        print(f"614,400-frame run {name}: {wall / 60:.1f} min (load {before} -> {out[name]['load_after']})",
              flush=True)
    return out


def main_modes(args: argparse.Namespace) -> None:
    """``--modes``: every mode over the MLP critic at both presets, then the valuation's switches."""
    torch.set_num_threads(args.threads or 1)
    checkpoint = args.checkpoint if Path(args.checkpoint, "config.json").exists() else None
    pairs = 1 if args.quick else args.pairs
    backbone = None if checkpoint else args.backbone
    if args.full_runs:
        names = ["mlp", *args.mode_names] if args.with_mlp else list(args.mode_names)
        runs = full_runs(names, args.backbone, args.threads or 1, ROOT / "runs" / "bench_vlcm_critic" / "614k",
                         args.model)
        label = "_".join(n.replace("vlcm_", "") for n in names)
        tag = f"_{args.tag}" if args.tag else ""
        path = write_results(f"vlcm_critic_runs_{args.backbone}{tag}_{label}",
                             {"command": " ".join(sys.argv), "model": args.model, "runs": runs})
        print(f"wrote {path}")
        return
    results: dict = {"checkpoint": checkpoint, "backbone": backbone or "tiny", "model": args.model,
                     "threads": args.threads or 1, "quick": args.quick,
                     "command": " ".join(sys.argv), "modes": {}, "valuation": {}}
    started = time.perf_counter()
    for preset in args.presets:
        results["modes"][preset] = out = compare_modes(preset, pairs, checkpoint, args.threads or 1, args.quick,
                                                       ["mlp", *args.mode_names], backbone, args.model)
        for name, m in out["mean"].items():
            ratio = "" if name == "mlp" else (f" = {out['ratio_over_mlp'][name]:.2f}x MLP (pairs "
                                              f"{[round(x, 2) for x in out['pair_ratios'][name]]})")
            print(f"{preset} {name}: iteration {m['iteration_s']:.2f} s (collection {m['collection_s']:.2f}, "
                  f"critic {m['critic_s']:.2f}, update {m['training_s']:.2f}){ratio}")
    for preset in [] if args.skip_valuation else args.presets:
        results["valuation"][preset] = v = valuation_variants(preset, pairs, checkpoint, args.quick, backbone,
                                                              args.model)
        for name, s in v["mean_s"].items():
            print(f"{preset} valuation {name}: {s:.2f} s (max |difference| {v['max_abs_difference'][name]:.1e})")
    results["wall_s"] = time.perf_counter() - started
    name = "vlcm_critic_modes" + (f"_{backbone}" if backbone and backbone != "tiny" else "")
    name += f"_{args.tag}" if args.tag else ""
    name += "_quick" if args.quick else ""
    print(f"wrote {write_results(name, results)}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default=str(ROOT / "runs" / "vlcm" / "tiny-none" / "checkpoint"))
    parser.add_argument("--iterations", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--threads", type=int, default=None, help="torch threads of every run (train threads=)")
    parser.add_argument("--before", default=None, help="a checkout whose marl_vlcm to time as vlcm-before")
    parser.add_argument("--preset", choices=list(SETUPS), default="bench")
    parser.add_argument("--skip-throughput", action="store_true")
    parser.add_argument("--in-process", action="store_true",
                        help="alternate single iterations of both critics' trainers in this process (not --before)")
    parser.add_argument("--modes", action="store_true",
                        help="every VLCM mode over the MLP critic at preset=offroad and preset=rware (section 3)")
    parser.add_argument("--pairs", type=int, default=3, help="--modes: alternating pairs after the warm-up")
    parser.add_argument("--quick", action="store_true", help="--modes: tiny batches and one pair (a smoke run)")
    parser.add_argument("--mode-names", nargs="+", default=[m for m in MODES if m != "mlp"],
                        choices=[m for m in MODES if m != "mlp"], help="--modes: the VLCM modes (each against mlp)")
    parser.add_argument("--skip-valuation", action="store_true", help="--modes: leave out the valuation switches")
    parser.add_argument("--full-runs", action="store_true",
                        help="--modes: one 614,400-frame Offroad train run per mode (--mode-names; --with-mlp adds "
                             "mlp), its wall-clock (results vlcm_critic_runs_<backbone>_<modes>.json)")
    parser.add_argument("--with-mlp", action="store_true", help="--full-runs: also the MLP critic's run")
    parser.add_argument("--model", nargs="*", default=[], metavar="KEY=VALUE",
                        help="--modes: more model settings of the untrained VLCM, e.g. vision=efficientnet-lite0 "
                             "text=minilm film=true vision_resolution=32 (critic.model.KEY=VALUE)")
    parser.add_argument("--tag", default=None, help="--modes: a suffix of the results file (another --model)")
    parser.add_argument("--presets", nargs="+", default=list(MODE_PRESETS), choices=list(MODE_PRESETS),
                        help="--modes: the presets measured")
    parser.add_argument("--backbone", default="tiny", choices=["tiny", "tiny-4tok"],
                        help="--modes without a checkpoint: the VLCM's backbone (results "
                             "vlcm_critic_modes_<backbone>.json for another than tiny)")
    args = parser.parse_args()
    if args.modes:
        main_modes(args)
        return
    if args.threads:
        torch.set_num_threads(args.threads)
    checkpoint = args.checkpoint if Path(args.checkpoint, "config.json").exists() else None
    torch.manual_seed(0)
    results: dict = {"checkpoint": checkpoint, "threads": args.threads, "preset": args.preset,
                     "command": " ".join(sys.argv)}
    if not args.skip_throughput:
        before = load()
        results["throughput"] = t = {**throughput(checkpoint, envs=8, steps=64), "load_before": before}
        t["load_after"] = load()
        print(f"valuation at H=32: cached {t['cached_states_per_s']:.0f} states/s, naive "
              f"{t['naive_states_per_s']:.1f} states/s, ratio {t['ratio']:.1f}x (max |difference| "
              f"{t['max_abs_difference']:.1e}; load {t['load_before']})")
    setup = SETUPS[args.preset]
    envs, frames = setup["envs"], setup["frames"]
    results["render"] = render_cost(envs=envs, steps=100)
    vlcm = ["critic=vlcm", "critic.mode=frozen"] + ([f"critic.checkpoint={checkpoint}"] if checkpoint else [])
    variants = [("mlp", ["critic=mlp", *setup["mlp"]], None), ("vlcm", vlcm, None)]
    if args.before:
        variants.append(("vlcm_before", vlcm, args.before))
    runs: dict[str, list[dict]] = {name: [] for name, _, _ in variants}
    if args.in_process:
        runs = alternate_iterations({name: critic for name, critic, source in variants if source is None},
                                    args.iterations, envs, frames, setup["overrides"],
                                    ROOT / "runs" / "bench_vlcm_critic" / "in_process")
    for repeat in range(0 if args.in_process else args.repeats):  # alternate, so all see the same machine state
        for name, critic, source in variants:
            runs[name].append(train_split(ROOT / "runs" / "bench_vlcm_critic" / f"{name}{repeat}", critic,
                                          args.iterations, envs, frames, args.threads, setup["overrides"], source))
            print(name, repeat, json.dumps(runs[name][-1]))
    keys = ("collection_s", "critic_s", "training_s", "iteration_s")
    split = {name: {k: float(np.mean([r[k] for r in reps])) for k in keys} for name, reps in runs.items()}
    for name in split:
        split[name]["rendering_s"] = results["render"]["render_s_per_frame"] * frames if name != "mlp" else 0.0
    # the ratio of each repeat's pair (the runs next to each other saw the same load), and their mean
    pairs = {name: [v["iteration_s"] / m["iteration_s"] for v, m in zip(runs[name], runs["mlp"])]
             for name in runs if name != "mlp"}
    results.update({"frames_per_iteration": frames, "num_envs": envs, "iterations": args.iterations,
                    "mode": "in-process, alternating iterations" if args.in_process else "alternating runs",
                    "runs": runs, "split": split, "pair_ratios": pairs,
                    "overhead_ratio": split["vlcm"]["iteration_s"] / split["mlp"]["iteration_s"]})
    if "vlcm_before" in split:
        results["overhead_ratio_before"] = split["vlcm_before"]["iteration_s"] / split["mlp"]["iteration_s"]
    for name, s in split.items():
        extra = f" (rendering ~{s['rendering_s']:.2f})" if s["rendering_s"] else ""
        print(f"{name}: iteration {s['iteration_s']:.2f} s = collection {s['collection_s']:.2f}{extra} + critic "
              f"{s['critic_s']:.2f} + actor/critic update {s['training_s']:.2f}")
    print(f"overhead: VLCM iteration / MLP iteration = {results['overhead_ratio']:.2f}x (pairs "
          f"{[round(x, 2) for x in pairs['vlcm']]})")
    if "vlcm_before" in split:
        print(f"before: {results['overhead_ratio_before']:.2f}x (pairs {[round(x, 2) for x in pairs['vlcm_before']]})")
    name = "vlcm_critic" if args.preset == "bench" else f"vlcm_critic_{args.preset}"
    print(f"wrote {write_results(name, results)}")


if __name__ == "__main__":
    main()
