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
  ``python -m marl_vlcm.cli train env=vmas/balance critic=mlp seed=S run_dir=DIR preset=benchmarl precision=P``
  (``.venv/bin/python`` when this checkout has one, else the interpreter running this script), which must write
  ``DIR/summary.json`` with ``frames``, ``wall_s``, ``train_fps``, ``fps``, ``final_team_return`` and ``curve``.
  When that command fails or its summary is missing, the failure is reported and the BenchMARL half still written.
- ``--baseline-ref REF`` adds ``baseline_fp32``: our fp32 run from commit REF (exported with ``git archive``),
  in the same alternation, for the before/after of a change (ratio and Welch test against it too).

Frames/s are given three ways: ``train_fps`` = frames / (sum of collection + training time), the median of the
per-iteration figures over all seeds (with their range), and ``fps`` = frames / wall-clock of the whole command
(process start-up, imports and env construction included). Ratios are given as the ratio of the means and per
seed (the runs of one seed ran next to each other), so the spread that machine noise leaves is visible.

Run: ``python benchmarks/bench_benchmarl.py [--seeds 0 1 2] [--iters 5] [--threads N] [--baseline-ref REF] [--skip-ours]
[--skip-benchmarl]``
(writes ``benchmarks/results/benchmarl.json`` and prints a markdown table; run folders go under
``benchmarks/benchmarl_ref/runs/``, which the ``runs/`` rule of .gitignore already ignores).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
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
OURS_PY = REPO / ".venv" / "bin" / "python"  # falls back to the interpreter running this script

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


def thread_env(threads: int | None) -> dict:
    """The environment of a run: ``OMP_NUM_THREADS`` set when ``threads`` is given (torch reads it at start)."""
    return {**os.environ, **({"OMP_NUM_THREADS": str(threads)} if threads else {})}


def run_benchmarl(seed: int, iters: int, run_dir: Path, threads: int | None = None) -> dict:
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
        done = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, cwd=run_dir, env=thread_env(threads))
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


def ours_python() -> str:
    return str(OURS_PY) if OURS_PY.exists() else sys.executable


def run_ours(seed: int, run_dir: Path, extra: list[str], timeout: float, source: Path = REPO,
             threads: int | None = None) -> dict:
    """One ``marl-vlcm train`` run of the code under ``source`` (this checkout, or an exported baseline
    commit); its ``summary.json`` plus our own wall-clock of the command."""
    if run_dir.exists():
        shutil.rmtree(run_dir)
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    cmd = [ours_python(), "-m", "marl_vlcm.cli", "train", "env=vmas/balance", "critic=mlp", f"seed={seed}",
           f"run_dir={run_dir}", "preset=benchmarl", *extra]
    env = {**thread_env(threads), "PYTHONPATH": str(source)}
    log = run_dir.with_suffix(".log")
    start = time.perf_counter()
    try:
        with log.open("w") as f:
            done = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, cwd=source, timeout=timeout, env=env)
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


def iteration_fps(run: dict) -> list[float]:
    """Frames/s of each iteration of a run (collection + training; ours also counts its value pass)."""
    return [c.get("fps", c.get("time/fps")) for c in run["curve"]]


def summarize(runs: list[dict]) -> dict:
    summary = {key: mean_std([r[key] for r in runs]) for key in ("train_fps", "fps", "final_team_return", "wall_s")}
    per_iter = [f for r in runs for f in iteration_fps(r)]
    summary["iteration_fps_median"] = statistics.median(per_iter) if per_iter else math.nan
    summary["iteration_fps_range"] = [min(per_iter), max(per_iter)] if per_iter else []
    return summary


def ratio_over(reference: dict, part: dict) -> dict:
    """Frames/s of ``part`` over ``reference``: ratio of means, per seed (runs of one seed ran side by side)
    and of the per-iteration medians."""
    a, b = reference["summary"], part["summary"]
    by_seed = {r["seed"]: r["train_fps"] for r in reference["runs"]}
    per_seed = {r["seed"]: r["train_fps"] / by_seed[r["seed"]] for r in part["runs"] if r["seed"] in by_seed}
    return {"train_fps": b["train_fps"]["mean"] / a["train_fps"]["mean"], "fps": b["fps"]["mean"] / a["fps"]["mean"],
            "train_fps_per_seed": per_seed,
            "train_fps_per_seed_range": [min(per_seed.values()), max(per_seed.values())] if per_seed else [],
            "iteration_fps_median": b["iteration_fps_median"] / a["iteration_fps_median"]}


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
    # one seed a side: no standard error, so no verdict (None) rather than a comparison with NaN
    return {"difference": diff, "standard_error": se, "welch_p": p,
            "no_worse_beyond_noise": None if math.isnan(se) else diff >= -2 * se}


def fmt(stat: dict, digits: int = 1) -> str:
    if not stat["n"]:
        return "n/a"
    return f"{stat['mean']:.{digits}f} ± {stat['std']:.{digits}f}"


def table(results: dict) -> str:
    rows = ["| system | seeds | frames/s (collection+training), mean ± std over seeds | median per iteration "
            "(min-max) | frames/s (wall) | episode return, last iteration |",
            "|---|---|---|---|---|---|"]
    for name in results["systems"]:
        part = results.get(name)
        if part is None or not part["runs"]:
            continue
        s = part["summary"]
        seeds = ",".join(str(r["seed"]) for r in part["runs"])
        low, high = s["iteration_fps_range"]
        rows.append(f"| {name} | {seeds} | {fmt(s['train_fps'])} | "
                    f"{s['iteration_fps_median']:.0f} ({low:.0f}-{high:.0f}) "
                    f"| {fmt(s['fps'])} | {fmt(s['final_team_return'], 3)} |")
    for name, ratio in results.get("ratio_over_benchmarl", {}).items():
        low, high = ratio["train_fps_per_seed_range"] or [math.nan, math.nan]
        rows.append(f"| {name} / benchmarl | | **{ratio['train_fps']:.2f}x** (per seed {low:.2f}-{high:.2f}x) | "
                    f"{ratio['iteration_fps_median']:.2f}x | {ratio['fps']:.2f}x | |")
    for name, ratio in results.get("ratio_over_baseline", {}).items():
        low, high = ratio["train_fps_per_seed_range"] or [math.nan, math.nan]
        rows.append(f"| {name} / baseline_fp32 | | {ratio['train_fps']:.2f}x (per seed {low:.2f}-{high:.2f}x) | "
                    f"{ratio['iteration_fps_median']:.2f}x | {ratio['fps']:.2f}x | |")
    return "\n".join(rows)


def export_baseline(ref: str, into: Path) -> Path:
    """The tree of commit ``ref`` (``git archive``) under ``into``: the code our runs are compared with."""
    into.mkdir(parents=True, exist_ok=True)
    archive = subprocess.run(["git", "-C", str(REPO), "archive", ref], capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    return into


# --------------------------------------------------------------------------------------------------------- main

def run_seeds(args, results: dict, ours: dict[str, tuple[list[str], Path]], runs_dir: Path) -> None:
    """Every seed's BenchMARL run and our runs, one after another, each into ``results``."""
    for seed in args.seeds:
        if not args.skip_benchmarl:
            print(f"[benchmarl] seed {seed} ...", flush=True)
            try:
                r = run_benchmarl(seed, args.iters, runs_dir / f"benchmarl_seed{seed}", args.threads)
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
        for name, (extra, source) in ours.items():
            print(f"[{name}] seed {seed} ...", flush=True)
            try:
                r = run_ours(seed, runs_dir / f"{name}_seed{seed}", extra, args.ours_timeout, source, args.threads)
                results[name]["runs"].append(r)
                print(f"[{name}] seed {seed}: {r['frames']} frames, {r['train_fps']:.0f} frames/s "
                      f"(collection+training), {r['fps']:.0f} frames/s wall ({r['wall_s']:.1f} s), "
                      f"per iteration {[round(f) for f in iteration_fps(r)]}, "
                      f"return {[round(c['train/team_return'], 3) for c in r['curve']]}", flush=True)
                if "benchmarl" in results and r["frames"] != args.iters * FRAMES_PER_ITER:
                    print(f"[{name}] WARNING: {r['frames']} frames, BenchMARL ran "
                          f"{args.iters * FRAMES_PER_ITER}", flush=True)
            except RuntimeError as e:
                results[name]["errors"].append({"seed": seed, "error": str(e)})
                print(f"[{name}] seed {seed} FAILED: {e}", flush=True)


def compare_systems(results: dict, ours: dict[str, tuple[list[str], Path]]) -> None:
    """Summaries per system, and our runs' throughput ratios and return tests against BenchMARL and the baseline."""
    for name in results["systems"]:
        results[name]["summary"] = summarize(results[name]["runs"])
    if results.get("benchmarl", {}).get("runs"):
        results["ratio_over_benchmarl"] = {name: ratio_over(results["benchmarl"], results[name])
                                           for name in ours if results[name]["runs"]}
        results["return_vs_benchmarl"] = {name: return_test(results["benchmarl"]["runs"], results[name]["runs"])
                                          for name in ours if results[name]["runs"]}
    if results.get("baseline_fp32", {}).get("runs"):
        others = [name for name in ours if name != "baseline_fp32" and results[name]["runs"]]
        results["ratio_over_baseline"] = {name: ratio_over(results["baseline_fp32"], results[name]) for name in others}
        results["return_vs_baseline"] = {name: return_test(results["baseline_fp32"]["runs"], results[name]["runs"])
                                         for name in others}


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
    parser.add_argument("--baseline-ref", default=None,
                        help="also run our fp32 from this git commit (exported with git archive) as baseline_fp32, "
                             "side by side: the before/after of a change")
    parser.add_argument("--threads", type=int, default=None,
                        help="OMP_NUM_THREADS for every run, BenchMARL's and ours (default: torch's own choice)")
    parser.add_argument("--ours-timeout", type=float, default=3600.0, help="seconds per run of ours")
    parser.add_argument("--runs-dir", type=Path, default=RUNS)
    args = parser.parse_args()

    stamp = time.strftime("%Y%m%d-%H%M%S")
    load_before = list(os.getloadavg())
    runs_dir = args.runs_dir / stamp
    results: dict = {"task": "vmas/balance", "seeds": args.seeds, "iters": args.iters,
                     "frames_per_iter": FRAMES_PER_ITER, "runs_dir": str(runs_dir), "threads": args.threads,
                     "command": "python benchmarks/bench_benchmarl.py " + " ".join(sys.argv[1:])}
    if not args.skip_benchmarl:
        results["benchmarl"] = {"versions": ensure_benchmarl_venv(), "runs": [], "errors": []}
    ours: dict[str, tuple[list[str], Path]] = {}
    if args.baseline_ref and not args.skip_ours:
        commit = subprocess.run(["git", "-C", str(REPO), "rev-parse", args.baseline_ref], capture_output=True,
                                text=True, check=True).stdout.strip()
        ours["baseline_fp32"] = (["precision=fp32", *args.ours_extra],
                                 export_baseline(commit, runs_dir / "baseline_src"))
        results["baseline_commit"] = commit
    if not args.skip_ours:
        ours.update({f"ours_{p}": ([f"precision={p}", *args.ours_extra], REPO) for p in args.ours_precisions})
    results["systems"] = ([] if args.skip_benchmarl else ["benchmarl"]) + list(ours)
    for name, (extra, source) in ours.items():
        results[name] = {"command": f"PYTHONPATH={source} python -m marl_vlcm.cli train env=vmas/balance critic=mlp "
                                    f"seed=S run_dir=DIR preset=benchmarl {' '.join(extra)}".strip(),
                         "runs": [], "errors": []}

    run_seeds(args, results, ours, runs_dir)
    compare_systems(results, ours)

    print()
    print(f"VMAS balance, MAPPO, {args.iters} x {FRAMES_PER_ITER} frames, seeds {args.seeds}, run alternately "
          f"(mean ± std over seeds; per seed = ratio of the runs of one seed, which ran side by side; "
          f"return = episode return averaged over agents)")
    print()
    print(table(results))
    for against in ("benchmarl", "baseline"):
        for name, test in results.get(f"return_vs_{against}", {}).items():
            print(f"{name} return - {against}: {test['difference']:+.3f} (standard error "
                  f"{test['standard_error']:.3f}, Welch p={test['welch_p']:.2f}): "
                  + ("not testable with one seed a side" if test["no_worse_beyond_noise"] is None else
                     f"{'no worse' if test['no_worse_beyond_noise'] else 'WORSE'} beyond seed noise "
                     "(difference >= -2 SE)"))
    for name in results["systems"]:
        for err in results[name]["errors"]:
            print(f"\n{name} seed {err['seed']} failed:\n{err['error']}")
    results["load_average_1_5_15_min_before_after"] = [load_before, list(os.getloadavg())]
    path = write_results("benchmarl", results)
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
