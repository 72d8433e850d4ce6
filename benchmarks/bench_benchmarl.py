"""Side-by-side benchmark: BenchMARL 1.5.2's default MAPPO versus our ``marl-vlcm train`` on VMAS balance.

For every seed the systems run one after the other (BenchMARL seed 0, ours seed 0, BenchMARL seed 1, ...) so
that machine noise hits both alike. Each run is 5 iterations of 6,000 frames (30,000 frames).

- BenchMARL runs in its own venv, ``benchmarks/.benchmarl-venv`` (created and filled on first use; it must stay out
  of git). BenchMARL pins torchrl<0.12 and cannot share our venv. Its run is
  ``python -m benchmarl.run algorithm=mappo task=vmas/balance seed=S experiment.max_n_iters=5 ...``; its CSV logger
  writes one file per scalar under the run folder, from which we read the per-iteration collection and training
  timers, the frame counter and ``collection_agents_reward_episode_reward_mean`` (the episode return, averaged over
  the episodes that ended in that iteration and over the agents; in balance all agents get the same reward, so it
  is the shared team reward, not a sum over the 4 agents).
- Ours, once per ``--ours-precisions`` (default fp32 and bf16, the latter with mixed-precision networks):
  ``.venv/bin/marl-vlcm train env=vmas/balance critic=mlp seed=S run_dir=DIR preset=benchmarl precision=P``, which must
  write ``DIR/summary.json`` with ``frames``, ``wall_s``, ``train_fps``, ``fps``, ``final_team_return`` and ``curve``.
  When that command fails or its summary is missing, the failure is reported and the BenchMARL half still written.

Frames/s are given two ways: ``train_fps`` = frames / (sum of collection + training time) and ``fps`` = frames /
wall-clock of the whole command (process start-up, imports and env construction included).

Run: ``.venv/bin/python benchmarks/bench_benchmarl.py [--seeds 0 1 2] [--iters 5] [--skip-ours] [--skip-benchmarl]``
(writes ``benchmarks/results/benchmarl.json`` and prints a markdown table; run folders go under
``benchmarks/benchmarl_ref/runs/``, which the ``runs/`` rule of .gitignore already ignores).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

from common import write_results

BENCH = Path(__file__).resolve().parent
REPO = BENCH.parent
VENV = BENCH / ".benchmarl-venv"
VENV_PY = VENV / "bin" / "python"
RUNS = BENCH / "benchmarl_ref" / "runs"
OURS_CLI = REPO / ".venv" / "bin" / "marl-vlcm"

BENCHMARL_VERSION = "1.5.2"
TORCH_VERSION = "2.13.0"
FRAMES_PER_ITER = 6000  # BenchMARL's experiment.on_policy_collected_frames_per_batch
# One resolve with torch pinned keeps the local CPU wheel and pulls no CUDA wheels (NOTES' three-step recipe ends
# with the same packages plus ~4 GB of unused nvidia-* and triton wheels). torchvision 0.28.0 comes along as a
# BenchMARL requirement; it does not import beside the CPU torch, but nothing on this path imports it.
INSTALL_STEPS = [[f"torch=={TORCH_VERSION}", f"benchmarl[vmas]=={BENCHMARL_VERSION}"]]
IMPORT_CHECK = ("import torch, torchrl, tensordict, vmas, benchmarl, benchmarl.run; "
                "from importlib.metadata import version; "
                "print(version('benchmarl'), torch.__version__, torchrl.__version__, tensordict.__version__, "
                "vmas.__version__)")

RETURN_SCALARS = ("collection_agents_reward_episode_reward_mean", "collection_reward_episode_reward_mean")


# --------------------------------------------------------------------------------------------------- BenchMARL venv

def benchmarl_versions() -> str | None:
    """Versions string of the BenchMARL venv, or None when it is missing or broken."""
    if not VENV_PY.exists():
        return None
    done = subprocess.run([str(VENV_PY), "-c", IMPORT_CHECK], capture_output=True, text=True)
    if done.returncode != 0:
        return None
    line = done.stdout.strip().splitlines()[-1]
    return line if line.split()[0] == BENCHMARL_VERSION and line.split()[1].startswith(TORCH_VERSION) else None


def ensure_benchmarl_venv() -> str:
    """Create and fill ``benchmarks/.benchmarl-venv`` if needed; return 'benchmarl torch torchrl tensordict vmas'."""
    versions = benchmarl_versions()
    if versions:
        return versions
    if VENV.exists():
        print(f"[setup] {VENV} does not import BenchMARL {BENCHMARL_VERSION}; rebuilding it", flush=True)
        shutil.rmtree(VENV)
    print(f"[setup] creating {VENV} (keep it out of git)", flush=True)
    subprocess.run([sys.executable, "-m", "venv", str(VENV)], check=True)
    for step in INSTALL_STEPS:
        print(f"[setup] pip install {' '.join(step)}", flush=True)
        subprocess.run([str(VENV_PY), "-m", "pip", "install", "-q", *step], check=True)
    versions = benchmarl_versions()
    if not versions:
        raise SystemExit(f"BenchMARL venv {VENV} was built but does not import BenchMARL {BENCHMARL_VERSION} "
                         f"with torch {TORCH_VERSION}: run `{VENV_PY} -c \"{IMPORT_CHECK}\"` to see why")
    return versions


# --------------------------------------------------------------------------------------------------- BenchMARL runs

def read_scalar(path: Path) -> list[float]:
    """One BenchMARL CSV scalar (rows ``step,value``) as a list of values ordered by step."""
    with path.open() as f:
        rows = sorted((int(float(step)), float(value)) for step, value in csv.reader(f) if step)
    return [value for _, value in rows]


def parse_benchmarl_dir(run_dir: Path) -> dict:
    """Per-iteration timers, frames and returns from the CSV logger's ``scalars`` folder under ``run_dir``."""
    folders = sorted(run_dir.glob("**/scalars"))
    if not folders:
        raise RuntimeError(f"no BenchMARL scalars folder under {run_dir}")
    scalars = {p.stem: p for p in folders[0].glob("*.csv")}
    return_key = next((k for k in RETURN_SCALARS if k in scalars), None)
    if return_key is None:
        raise RuntimeError(f"no episode-return scalar among {sorted(scalars)}")
    collection = read_scalar(scalars["timers_collection_time"])
    training = read_scalar(scalars["timers_training_time"])
    total_frames = read_scalar(scalars["counters_total_frames"])
    returns = read_scalar(scalars[return_key])
    return {"scalars_available": sorted(scalars), "return_scalar": return_key,
            "collection_s": collection, "training_s": training,
            "iteration_s": read_scalar(scalars["timers_iteration_time"]),
            "total_frames": total_frames, "episode_return": returns}


def run_benchmarl(seed: int, iters: int, run_dir: Path) -> dict:
    """One BenchMARL MAPPO run on vmas/balance; timings and curve from its CSVs."""
    if run_dir.exists():
        shutil.rmtree(run_dir)
    run_dir.mkdir(parents=True)
    cmd = [str(VENV_PY), "-m", "benchmarl.run", "algorithm=mappo", "task=vmas/balance", f"seed={seed}",
           f"experiment.max_n_iters={iters}", "experiment.max_n_frames=null",
           "experiment.evaluation=False", "experiment.render=False", "experiment.loggers=[csv]",
           "experiment.create_json=False", "experiment.sampling_device=cpu", "experiment.train_device=cpu",
           "experiment.buffer_device=cpu", f"hydra.run.dir={run_dir}"]
    log = run_dir.with_suffix(".log")
    start = time.perf_counter()
    with log.open("w") as f:
        done = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, cwd=run_dir)
    wall = time.perf_counter() - start
    if done.returncode != 0:
        raise RuntimeError(f"BenchMARL exited with {done.returncode}; see {log}:\n{tail(log)}")
    parsed = parse_benchmarl_dir(run_dir)
    frames = int(parsed["total_frames"][-1])
    compute = sum(parsed["collection_s"]) + sum(parsed["training_s"])
    later = sum(parsed["collection_s"][1:]) + sum(parsed["training_s"][1:])
    curve = [{"frames": int(n), "team_return": r, "fps": FRAMES_PER_ITER / (c + t)}
             for n, r, c, t in zip(parsed["total_frames"], parsed["episode_return"],
                                   parsed["collection_s"], parsed["training_s"])]
    return {"seed": seed, "frames": frames, "wall_s": wall, "train_fps": frames / compute, "fps": frames / wall,
            "train_fps_after_first_iter": (frames - FRAMES_PER_ITER) / later if later > 0 else math.nan,
            "final_team_return": parsed["episode_return"][-1], "curve": curve, "run_dir": str(run_dir),
            **{k: parsed[k] for k in ("collection_s", "training_s", "iteration_s", "return_scalar",
                                      "scalars_available")}}


def benchmarl_config(run_dir: Path) -> dict | str:
    """The effective config BenchMARL logged (hydra's ``.hydra/config.yaml``), parsed when PyYAML is here."""
    path = run_dir / ".hydra" / "config.yaml"
    text = path.read_text()
    try:
        import yaml
    except ImportError:
        return text
    return yaml.safe_load(text)


# --------------------------------------------------------------------------------------------------------- ours

SUMMARY_KEYS = ("frames", "wall_s", "train_fps", "fps", "final_team_return", "curve")


def run_ours(seed: int, run_dir: Path, extra: list[str], timeout: float) -> dict:
    """One ``marl-vlcm train`` run; its ``summary.json`` plus our own wall-clock of the command."""
    if run_dir.exists():
        shutil.rmtree(run_dir)
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    if not OURS_CLI.exists():
        raise RuntimeError(f"{OURS_CLI} not found (run `make demo` or install the package into .venv)")
    cmd = [str(OURS_CLI), "train", "env=vmas/balance", "critic=mlp", f"seed={seed}", f"run_dir={run_dir}",
           "preset=benchmarl", *extra]
    log = run_dir.with_suffix(".log")
    start = time.perf_counter()
    try:
        with log.open("w") as f:
            done = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, cwd=REPO, timeout=timeout)
    except subprocess.TimeoutExpired:
        raise RuntimeError(f"`{' '.join(cmd)}` ran past {timeout:.0f} s; see {log}") from None
    wall = time.perf_counter() - start
    if done.returncode != 0:
        raise RuntimeError(f"`{' '.join(cmd)}` exited with {done.returncode}; see {log}:\n{tail(log)}")
    summary_path = run_dir / "summary.json"
    if not summary_path.exists():
        raise RuntimeError(f"`{' '.join(cmd)}` exited 0 but wrote no {summary_path}")
    summary = json.loads(summary_path.read_text())
    missing = [k for k in SUMMARY_KEYS if k not in summary]
    if missing:
        raise RuntimeError(f"{summary_path} lacks {missing}")
    return {"seed": seed, **{k: summary[k] for k in SUMMARY_KEYS}, "command_wall_s": wall, "run_dir": str(run_dir)}


# ---------------------------------------------------------------------------------------------------- reporting

def tail(path: Path, lines: int = 15) -> str:
    return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])


def mean_std(values: list[float]) -> dict:
    values = [float(v) for v in values]
    if not values:
        return {"mean": math.nan, "std": math.nan, "n": 0}
    return {"mean": statistics.fmean(values), "std": statistics.stdev(values) if len(values) > 1 else 0.0,
            "n": len(values)}


def summarize(runs: list[dict]) -> dict:
    return {key: mean_std([r[key] for r in runs]) for key in ("train_fps", "fps", "final_team_return", "wall_s")}


def return_test(reference: list[dict], runs: list[dict]) -> dict:
    """Is the final return of ``runs`` no worse than ``reference`` beyond seed noise? Welch's t-test, and
    the difference of means against twice its standard error."""
    from scipy import stats

    a = [r["final_team_return"] for r in reference]
    b = [r["final_team_return"] for r in runs]
    diff = statistics.fmean(b) - statistics.fmean(a)
    se = math.sqrt(statistics.variance(a) / len(a) + statistics.variance(b) / len(b)) if min(len(a), len(b)) > 1 \
        else math.nan
    p = float(stats.ttest_ind(b, a, equal_var=False).pvalue) if min(len(a), len(b)) > 1 else math.nan
    return {"difference": diff, "standard_error": se, "welch_p": p, "no_worse_beyond_noise": diff >= -2 * se}


def fmt(stat: dict, digits: int = 1) -> str:
    if not stat["n"]:
        return "n/a"
    return f"{stat['mean']:.{digits}f} ± {stat['std']:.{digits}f}"


def table(results: dict) -> str:
    rows = ["| system | seeds | frames/s (collection+training) | frames/s (wall) | wall s | "
            "episode return, last iteration |",
            "|---|---|---|---|---|---|"]
    for name in results["systems"]:
        part = results.get(name)
        if part is None:
            continue
        s = part["summary"]
        seeds = ",".join(str(r["seed"]) for r in part["runs"]) or "none"
        rows.append(f"| {name} | {seeds} | {fmt(s['train_fps'])} | {fmt(s['fps'])} | {fmt(s['wall_s'])} | "
                    f"{fmt(s['final_team_return'], 3)} |")
    for name, ratio in results.get("ratio_over_benchmarl", {}).items():
        rows.append(f"| {name} / benchmarl | | {ratio['train_fps']:.2f}x | {ratio['fps']:.2f}x | | |")
    return "\n".join(rows)


# --------------------------------------------------------------------------------------------------------- main

def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--iters", type=int, default=5, help="BenchMARL iterations of 6,000 frames (default 5)")
    parser.add_argument("--skip-ours", action="store_true")
    parser.add_argument("--skip-benchmarl", action="store_true")
    parser.add_argument("--ours-extra", nargs="*", default=[],
                        help="extra key=value overrides for `marl-vlcm train` (e.g. when --iters is not 5)")
    parser.add_argument("--ours-precisions", nargs="+", default=["fp32", "bf16"],
                        help="our runs per seed, one per precision (bf16: mixed-precision networks)")
    parser.add_argument("--ours-timeout", type=float, default=3600.0, help="seconds per run of ours")
    parser.add_argument("--runs-dir", type=Path, default=RUNS)
    args = parser.parse_args()

    stamp = time.strftime("%Y%m%d-%H%M%S")
    runs_dir = args.runs_dir / stamp
    results: dict = {"task": "vmas/balance", "seeds": args.seeds, "iters": args.iters,
                     "frames_per_iter": FRAMES_PER_ITER, "runs_dir": str(runs_dir)}
    if not args.skip_benchmarl:
        results["benchmarl"] = {"versions": ensure_benchmarl_venv(), "runs": [], "errors": []}
    ours = {} if args.skip_ours else {f"ours_{p}": [f"precision={p}", *args.ours_extra] for p in args.ours_precisions}
    results["systems"] = ([] if args.skip_benchmarl else ["benchmarl"]) + list(ours)
    for name, extra in ours.items():
        results[name] = {"command": f"{OURS_CLI} train env=vmas/balance critic=mlp seed=S run_dir=DIR "
                                    f"preset=benchmarl {' '.join(extra)}".strip(), "runs": [], "errors": []}

    for seed in args.seeds:
        if not args.skip_benchmarl:
            print(f"[benchmarl] seed {seed} ...", flush=True)
            try:
                r = run_benchmarl(seed, args.iters, runs_dir / f"benchmarl_seed{seed}")
                results["benchmarl"]["runs"].append(r)
                results["benchmarl"].setdefault("config", benchmarl_config(Path(r["run_dir"])))
                print(f"[benchmarl] seed {seed}: {r['frames']} frames, {r['train_fps']:.0f} frames/s "
                      f"(collection+training), {r['fps']:.0f} frames/s wall ({r['wall_s']:.1f} s), "
                      f"collection {[round(x, 2) for x in r['collection_s']]} s, "
                      f"training {[round(x, 2) for x in r['training_s']]} s, "
                      f"return {[round(c['team_return'], 3) for c in r['curve']]}", flush=True)
            except RuntimeError as e:
                results["benchmarl"]["errors"].append({"seed": seed, "error": str(e)})
                print(f"[benchmarl] seed {seed} FAILED: {e}", flush=True)
        for name, extra in ours.items():
            print(f"[{name}] seed {seed} ...", flush=True)
            try:
                r = run_ours(seed, runs_dir / f"{name}_seed{seed}", extra, args.ours_timeout)
                results[name]["runs"].append(r)
                print(f"[{name}] seed {seed}: {r['frames']} frames, {r['train_fps']:.0f} frames/s "
                      f"(collection+training), {r['fps']:.0f} frames/s wall ({r['wall_s']:.1f} s), "
                      f"return {[round(c['train/team_return'], 3) for c in r['curve']]}", flush=True)
                if "benchmarl" in results and r["frames"] != args.iters * FRAMES_PER_ITER:
                    print(f"[{name}] WARNING: {r['frames']} frames, BenchMARL ran "
                          f"{args.iters * FRAMES_PER_ITER}", flush=True)
            except RuntimeError as e:
                results[name]["errors"].append({"seed": seed, "error": str(e)})
                print(f"[{name}] seed {seed} FAILED: {e}", flush=True)

    for name in results["systems"]:
        results[name]["summary"] = summarize(results[name]["runs"])
    if results.get("benchmarl", {}).get("runs"):
        b = results["benchmarl"]["summary"]
        results["ratio_over_benchmarl"] = {
            name: {k: results[name]["summary"][k]["mean"] / b[k]["mean"] for k in ("train_fps", "fps")}
            for name in ours if results[name]["runs"]}
        results["return_vs_benchmarl"] = {name: return_test(results["benchmarl"]["runs"], results[name]["runs"])
                                          for name in ours if results[name]["runs"]}

    print()
    print(f"VMAS balance, MAPPO, {args.iters} x {FRAMES_PER_ITER} frames, seeds {args.seeds} "
          f"(mean ± std over seeds; return = episode return averaged over agents)")
    print()
    print(table(results))
    for name, test in results.get("return_vs_benchmarl", {}).items():
        print(f"{name} return - benchmarl: {test['difference']:+.3f} (standard error {test['standard_error']:.3f}, "
              f"Welch p={test['welch_p']:.2f}): {'no worse' if test['no_worse_beyond_noise'] else 'WORSE'} "
              "beyond seed noise (difference >= -2 SE)")
    for name in results["systems"]:
        for err in results[name]["errors"]:
            print(f"\n{name} seed {err['seed']} failed:\n{err['error']}")
    path = write_results("benchmarl", results)
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
