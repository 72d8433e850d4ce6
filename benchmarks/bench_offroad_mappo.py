"""Learned-critic MAPPO on offroad-3ag against the zero-noise scripted expert, over seeds.

For each training seed it runs ``marl-vlcm train env=offroad-3ag critic=mlp preset=offroad seed=S``
(a subprocess), then evaluates the final policy deterministically with ``marl-vlcm evaluate-policy`` on
fixed evaluation episodes. The expert (``make_expert(env, ExpertKnobs(), seed)``) plays exactly the same
episodes (same world seeds, the world's default ``max_steps``), so the ratio compares like with like:

* final return: the final policy on ``--episodes`` episodes from ``--eval-seed`` vs the expert on them;
* frames to 90%: the first point of the in-training deterministic eval curve (``eval.every_frames`` of the
  preset; episodes from seed ``10_000 + S``, as the trainer draws them) at or above 90% of the expert's
  mean on those same episodes.

Team return = sum over steps of the mean per-agent reward.

Run: ``.venv/bin/python benchmarks/bench_offroad_mappo.py [--seeds 0 1 2] [--frames N] [--episodes 32]``
(writes ``benchmarks/results/offroad_mappo.json`` and ``benchmarks/results/offroad_mappo.png``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf
from torchrl.envs.utils import ExplorationType, set_exploration_type

from marl_vlcm.algorithms.actor import ActorConfig, make_actor
from marl_vlcm.checkpoint import load_checkpoint
from marl_vlcm.envs import ExpertKnobs, make, make_expert
from marl_vlcm.envs.torchrl_env import episode_limit, make_train_env
from marl_vlcm.experiments.stats import frames_to
from marl_vlcm.keys import DONE, EPISODE_RETURN

from common import RESULTS, write_results

WORLD = "offroad-3ag"
PRESET = "offroad"
TARGET = 0.9
TRAIN_EVAL_SEED = 10_000  # the trainer evaluates seed S on episodes from 10_000 + S (jobs/train.py)
ROOT = Path(__file__).resolve().parents[1]
CLI = Path(sys.executable).with_name("marl-vlcm")


def world_seeds(seed: int, episodes: int) -> list[int]:
    """The per-episode world seeds that ``evaluate(..., episodes, seed)`` plays (first episode per env)."""
    env = make_train_env(WORLD, num_envs=episodes, seed=seed)
    env.reset()
    seeds = [int(s) for s in env.base_env.world_seeds]
    env.close()
    return seeds


def expert_return(world_seed: int) -> float:
    """Team return of the zero-noise expert on the episode of one world seed (default max_steps)."""
    env = make(WORLD)
    expert = make_expert(env, ExpertKnobs(), world_seed)
    env.reset(seed=world_seed)
    expert.reset(world_seed)
    total = 0.0
    while env.agents:
        _, rewards, _, _, _ = env.step(expert.act())
        total += float(np.mean(list(rewards.values())))
    return total


def expert_mean(seed: int, episodes: int) -> tuple[float, float]:
    returns = [expert_return(s) for s in world_seeds(seed, episodes)]
    return float(np.mean(returns)), float(np.std(returns))


@torch.no_grad()
def stochastic_return(checkpoint: Path, episodes: int, seed: int) -> float:
    """Mean team return of the final policy *sampling* its actions, on the same episodes (a diagnostic of
    how much the deterministic (tanh of the mean) policy loses to deadlocks that sampling escapes)."""
    state = load_checkpoint(checkpoint)
    actor_cfg = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(ActorConfig), state["config"]["actor"]))
    env = make_train_env(WORLD, num_envs=episodes, seed=seed)
    actor = make_actor(actor_cfg, env)
    actor.load_state_dict({k[len("actor."):]: v for k, v in state["learner"].items() if k.startswith("actor.")})
    with set_exploration_type(ExplorationType.RANDOM):
        rollout = env.rollout(episode_limit(WORLD, {}), actor, break_when_all_done=True, break_when_any_done=False)
    done = rollout["next", DONE].squeeze(-1)
    first = done.float().argmax(-1)
    returns = rollout["next", *EPISODE_RETURN].mean(-2).squeeze(-1)[torch.arange(episodes), first]
    env.close()
    return float(returns.mean())


def cli(*args: str, log: Path) -> None:
    """Run ``marl-vlcm <args>``, its output to ``log``; fail loudly with the log's tail."""
    env = {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    with log.open("w") as out:
        code = subprocess.run([str(CLI), *args], cwd=ROOT, stdout=out, stderr=subprocess.STDOUT, env=env).returncode
    if code:
        raise RuntimeError(f"marl-vlcm {' '.join(args)} exited with {code}:\n{log.read_text()[-3000:]}")


def eval_points(curve: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    points = [(p["frames"], p["eval/team_return"]) for p in curve if "eval/team_return" in p]
    frames, values = zip(*points)
    return np.array(frames), np.array(values, float)


def plot(runs: dict[int, dict], expert: float, path: Path, title: str) -> Path:
    """Mean ± std over seeds of the deterministic eval curve, the expert and its 90% line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = [eval_points(r["curve"]) for r in runs.values()]
    length = min(len(f) for f, _ in curves)
    frames = curves[0][0][:length]
    values = np.stack([v[:length] for _, v in curves])
    mean, std = values.mean(0), values.std(0)
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for seed, (f, v) in zip(runs, curves):
        ax.plot(f, v, lw=0.8, alpha=0.4, label=f"seed {seed}")
    ax.plot(frames, mean, "o-", color="C3", label=f"MAPPO mlp critic, mean ± std ({len(runs)} seeds)")
    ax.fill_between(frames, mean - std, mean + std, color="C3", alpha=0.2)
    ax.axhline(expert, color="k", ls="-", lw=1, label=f"expert {expert:.1f}")
    ax.axhline(TARGET * expert, color="k", ls="--", lw=1, label=f"{TARGET:.0%} of expert")
    ax.set(xlabel="frames", ylabel="deterministic eval team return", title=title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="training seeds")
    parser.add_argument("--frames", type=int, default=None, help="total_frames per seed (default: the preset's)")
    parser.add_argument("--episodes", type=int, default=32, help="final deterministic eval episodes")
    parser.add_argument("--eval-seed", type=int, default=20_000, help="seed of the final eval episodes")
    parser.add_argument("--runs", type=Path, default=ROOT / "runs" / "bench_offroad_mappo",
                        help="where the training runs go")
    args = parser.parse_args()

    start = time.perf_counter()
    ref_mean, ref_std = expert_mean(args.eval_seed, args.episodes)
    print(f"expert on {args.episodes} eval episodes (seed {args.eval_seed}): {ref_mean:.2f} ± {ref_std:.2f}")

    runs: dict[int, dict] = {}
    for seed in args.seeds:
        run_dir = (args.runs / f"seed{seed}").resolve()
        run_dir.mkdir(parents=True, exist_ok=True)
        overrides = [f"env={WORLD}", "critic=mlp", f"preset={PRESET}", f"seed={seed}", f"run_dir={run_dir}"]
        if args.frames is not None:
            overrides.append(f"total_frames={args.frames}")
        t0 = time.perf_counter()
        cli("train", *overrides, log=run_dir / "train.log")
        summary = json.loads((run_dir / "summary.json").read_text())
        cli("evaluate-policy", f"checkpoint={run_dir / 'checkpoint.pt'}", f"episodes={args.episodes}",
            f"seed={args.eval_seed}", "video=false", f"run_dir={run_dir / 'final_eval'}",
            log=run_dir / "evaluate.log")
        final = json.loads((run_dir / "final_eval" / "evaluation.json").read_text())
        eval_episodes = int(OmegaConf.load(run_dir / "config.yaml").eval.episodes)
        curve_ref, curve_ref_std = expert_mean(TRAIN_EVAL_SEED + seed, eval_episodes)
        evals = [(c["frames"], c["eval/team_return"]) for c in summary["curve"] if "eval/team_return" in c]
        reached = frames_to(np.array([f for f, _ in evals]), np.array([v for _, v in evals]), TARGET * curve_ref)[0]
        to_target = None if reached is None else int(reached)
        runs[seed] = {
            "final_return": final["eval/team_return"],
            "final_return_stochastic": stochastic_return(run_dir / "checkpoint.pt", args.episodes, args.eval_seed),
            "final_success": final.get("eval/success"),
            "final_episode_length": final["eval/episode_length"], "ratio": final["eval/team_return"] / ref_mean,
            "frames_to_90pct": to_target, "curve_expert": curve_ref, "curve_expert_std": curve_ref_std,
            "curve_ratio_final": summary["final_eval_return"] / curve_ref,
            "frames": summary["frames"], "train_fps": summary["train_fps"], "wall_s": time.perf_counter() - t0,
            "curve": [{k: p[k] for k in ("frames", "train/team_return", "eval/team_return", "eval/success")
                       if k in p} for p in summary["curve"]],
        }
        print(f"seed {seed}: final {final['eval/team_return']:.2f} ({runs[seed]['ratio']:.0%} of expert), "
              f"success {final.get('eval/success', float('nan')):.2f}, "
              f"stochastic {runs[seed]['final_return_stochastic']:.2f}, frames to 90%: {to_target}, "
              f"{runs[seed]['wall_s']:.0f} s")

    finals = np.array([r["final_return"] for r in runs.values()])
    reached = [r["frames_to_90pct"] for r in runs.values()]
    results = {
        "world": WORLD, "preset": PRESET, "critic": "mlp", "seeds": args.seeds, "target_fraction": TARGET,
        "eval_episodes": args.episodes, "eval_seed": args.eval_seed,
        "expert": {"mean": ref_mean, "std": ref_std},
        "final_return": {"mean": float(finals.mean()), "std": float(finals.std())},
        "ratio_to_expert": float(finals.mean() / ref_mean),
        "final_return_stochastic": {"mean": float(np.mean([r["final_return_stochastic"] for r in runs.values()])),
                                    "std": float(np.std([r["final_return_stochastic"] for r in runs.values()]))},
        "seeds_reaching_90pct_final": int(sum(r["ratio"] >= TARGET for r in runs.values())),
        "frames_to_90pct": {"per_seed": reached,
                            "mean_over_reaching": float(np.mean([f for f in reached if f is not None]))
                            if any(f is not None for f in reached) else None},
        "runs": {str(k): v for k, v in runs.items()},
        "wall_s": time.perf_counter() - start,
    }
    path = write_results("offroad_mappo", results)
    png = plot(runs, ref_mean, RESULTS / "offroad_mappo.png", f"{WORLD}: MAPPO (preset={PRESET}) vs expert")
    print("| seed | final return (det.) | ratio | success | stochastic | frames to 90% |\n|---|---|---|---|---|---|")
    for seed, r in runs.items():
        print(f"| {seed} | {r['final_return']:.2f} | {r['ratio']:.2f} | {r['final_success']} | "
              f"{r['final_return_stochastic']:.2f} | "
              f"{r['frames_to_90pct']} |")
    print(f"mean {finals.mean():.2f} ± {finals.std():.2f} = {results['ratio_to_expert']:.0%} of expert "
          f"{ref_mean:.2f} ± {ref_std:.2f}")
    print("wrote", path, "and", png)


if __name__ == "__main__":
    main()
