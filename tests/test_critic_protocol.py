"""``benchmarks/critic_protocol.py``: the seed aggregation (fast) and the whole runner at tiny scale (slow)."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def protocol():
    spec = importlib.util.spec_from_file_location("critic_protocol", ROOT / "benchmarks" / "critic_protocol.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def write_predictions(path: Path, truth: np.ndarray, pred: np.ndarray, episode: np.ndarray) -> str:
    rows = "".join(f"id,w,{t},{p},{p - 1},{p + 1},{e}\n" for t, p, e in zip(truth, pred, episode))
    path.write_text("split,world,truth,pred,lower,upper,episode\n" + rows)
    return str(path)


def test_seed_mean_ci_is_the_mean_of_the_seeds_with_a_shared_episode_bootstrap(protocol, tmp_path: Path) -> None:
    from marl_vlcm.jobs.evaluate_critic import value_metrics

    rng = np.random.default_rng(0)
    episode = np.repeat(np.arange(20), 3)
    truth = rng.normal(0, 1, 20)[episode] + rng.normal(0, 0.2, episode.size)
    seeds = [protocol.read_predictions(write_predictions(tmp_path / f"s{i}.csv", truth,
                                                         truth + rng.normal(0, 0.3 * (i + 1), truth.size), episode))
             [("id", "w")] for i in range(3)]
    mean = protocol.seed_mean_ci(seeds, resamples=200)
    for key in ("spearman", "mse", "picp"):
        expected = np.mean([value_metrics(s["pred"], s["truth"], s["lower"], s["upper"])[key] for s in seeds])
        assert mean[key] == pytest.approx(expected)
        assert mean["ci"][key][0] <= mean[key] <= mean["ci"][key][1]
    assert mean["episodes"] == 20 and mean["ci"]["mpiw"] == pytest.approx([2.0, 2.0])
    shuffled = dict(seeds[1], episode=seeds[1]["episode"][::-1].copy())
    with pytest.raises(ValueError, match="different clips"):
        protocol.seed_mean_ci([seeds[0], shuffled], resamples=10)


def test_adaptive_coverage_is_the_seed_mean_on_the_held_out_episodes(protocol, tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    episode = np.repeat(np.arange(10), 4)
    truth = rng.normal(0, 1, episode.size)
    seeds = [protocol.read_predictions(write_predictions(tmp_path / f"s{i}.csv", truth,
                                                         truth + rng.normal(0, 1.0, truth.size), episode))
             [("id", "w")] for i in range(2)]
    rows = [[{"k": 0, "margin_shift": 0.0, "ci": {"picp": [0, 1], "mpiw": [0, 1]}},
             {"k": 2, "margin_shift": shift, "ci": {"picp": [0, 1], "mpiw": [0, 1]}}] for shift in (0.5, -0.25)]
    out = protocol.adaptive_mean_ci(seeds, rows, resamples=200)
    held = episode >= 2
    for row, k in zip(out, (0, 2)):
        shifts = [r[k // 2]["margin_shift"] for r in rows]
        picp = np.mean([np.mean(np.abs(s["pred"][held] - truth[held]) <= 1 + shift) for s, shift in zip(seeds, shifts)])
        assert row["k"] == k and row["picp"] == pytest.approx(picp)
        assert row["mpiw"] == pytest.approx(np.mean([2 + 2 * shift for shift in shifts]))
        assert row["ci"]["picp"][0] <= row["picp"] <= row["ci"]["picp"][1]
        assert row["per_seed_ci"]["picp"] == [[0, 1], [0, 1]]


def test_comparisons_say_whether_the_intervals_separate(protocol) -> None:
    def recipe(spearman: float, ci: list[float]) -> dict:
        mean = {m: 0.0 for m in protocol.METRICS} | {"spearman": spearman}
        return {"worlds": {"id/w": {"mean": {**mean, "ci": {m: [0.0, 0.0] for m in protocol.METRICS}
                                             | {"spearman": ci}}}}}

    results = {"hint-on": {"td": recipe(0.9, [0.85, 0.95]), "mc": recipe(0.7, [0.6, 0.8])},
               "hint-off": {"td": recipe(0.88, [0.8, 0.9])}}
    rows = {(r["comparison"], r["metric"]): r["separate"] for r in protocol.comparisons(results)}
    assert rows[("hint-on: td vs mc", "spearman")] is True
    assert rows[("td: hint on vs off", "spearman")] is False
    assert ("mc: hint on vs off", "spearman") not in rows  # no hint-off mc run


@pytest.mark.slow
def test_protocol_runs_end_to_end_at_tiny_scale_and_resumes(protocol, tmp_path: Path) -> None:
    """Both recipes, one seed, collected data and evaluation; the hint-off sets where the Offroad world has
    the option, two runs at a time. A rerun reuses every finished run; another budget in the same root
    reuses none."""
    from marl_vlcm.envs.offroad.config import OffroadConfig

    hints = ["on", "off"] if "planner_hint" in {f.name for f in dataclasses.fields(OffroadConfig)} else ["on"]
    args = ["--tiny", "--seeds", "0", "--hints", *hints, "--root", str(tmp_path / "root"), "--out",
            str(tmp_path / "out"),
            "--parallel", "2"]
    payload = protocol.main(args)
    assert set(payload["results"]) == {f"hint-{h}" for h in hints}
    on = payload["results"]["hint-on"]
    assert list(on) == ["td", "mc"] and on["td"]["steps"] == on["mc"]["steps"] == [2]  # equal optimizer steps
    world = on["td"]["worlds"]["id/offroad-2ag"]
    assert world["mean"]["episodes"] == 6 and [a["k"] for a in world["adaptive"]] == [0, 1, 2]
    assert any(r["comparison"] == "hint-on: td vs mc" for r in payload["comparisons"])
    text = (tmp_path / "out.md").read_text()
    assert "| id/offroad-2ag | spearman |" in text and "hint-on: td vs mc, id/offroad-2ag, mse:" in text
    card = json.loads((tmp_path / "root/runs/td-hint-on-seed0/checkpoint/config.json").read_text())
    assert card["convention"] == "forward" and card["target"] == "td"
    summary = tmp_path / "root/runs/td-hint-on-seed0/summary.json"
    stamp = summary.stat().st_mtime_ns
    again = protocol.main(args)
    assert summary.stat().st_mtime_ns == stamp and again["results"] == payload["results"]
    partial = protocol.main([*args, "--seeds", "0", "1", "--report"])  # runs nothing; seed 1 is not run
    assert partial["results"] == payload["results"] and summary.stat().st_mtime_ns == stamp
    assert "td-hint-on-seed1" in partial["unfinished_runs"] and "td-hint-on-seed0" in partial["finished_runs"]
    assert not (tmp_path / "root/runs/td-hint-on-seed1").exists()
    if "off" in hints:  # one hint of a grid collected for both: its data are there, nothing is collected again
        off = protocol.main([*args[:3], "--hints", "off", *args[4 + len(hints):], "--report"])
        assert off["results"] == {"hint-off": payload["results"]["hint-off"]}
    # another budget in the same root: no run of it is finished (the grid would move the old ones aside, never
    # reuse them)
    with pytest.raises(SystemExit, match="no run of this plan is finished yet"):
        protocol.main([*args, "--pretrain-extra", "lr=1e-4", "--report"])
    assert summary.stat().st_mtime_ns == stamp and not list((tmp_path / "root/runs").glob("*.stale*"))


def test_protocol_variants_pair_clip_by_clip(tmp_path: Path) -> None:
    """``benchmarks/protocol_variants.py``: a variant with smaller errors on the same clips is better on
    Spearman and MSE (the paired CI excludes 0); a variant equal to the reference is inside the noise;
    variants evaluated on other clips are refused."""
    spec = importlib.util.spec_from_file_location("protocol_variants", ROOT / "benchmarks" / "protocol_variants.py")
    variants = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(variants)
    rng = np.random.default_rng(0)
    episode = np.repeat(np.arange(30), 4)
    truth = rng.normal(0, 1, 30)[episode] + rng.normal(0, 0.2, episode.size)

    def seeds(noise: float, name: str) -> list[dict]:
        return [variants.read_predictions(write_predictions(tmp_path / f"{name}{i}.csv", truth,
                                                            truth + rng.normal(0, noise, truth.size), episode))
                for i in range(3)]

    reference = seeds(0.8, "ref")
    better = variants.paired_differences(seeds(0.2, "good"), reference, resamples=300)["id/w"]
    assert better["verdict"]["spearman"] == "better" and better["verdict"]["mse"] == "better"
    assert better["difference"]["mse"] < 0 < better["difference"]["spearman"]
    same = variants.paired_differences(reference, reference, resamples=300)["id/w"]
    assert set(same["verdict"].values()) == {"inside"} and same["difference"]["spearman"] == 0.0
    shifted = [{key: {**value, "episode": value["episode"] + 1} for key, value in p.items()} for p in reference]
    with pytest.raises(ValueError, match="evaluated on different clips"):
        variants.paired_differences(shifted, reference, resamples=10)


def test_protocol_variants_pairs_two_recipes_of_one_tag(tmp_path: Path) -> None:
    """``--variant-recipe td --reference-recipe mc``: TD against MC runs of the same tag, labelled by recipe."""
    spec = importlib.util.spec_from_file_location("protocol_variants", ROOT / "benchmarks" / "protocol_variants.py")
    variants = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(variants)
    rng = np.random.default_rng(1)
    episode = np.repeat(np.arange(30), 4)
    truth = rng.normal(0, 1, 30)[episode]
    for recipe, noise in (("td", 0.1), ("mc", 0.9)):
        for seed in (0, 1):
            run = tmp_path / "runs-causal" / variants.run_name("t", recipe, "off", seed)
            (run / "evaluation").mkdir(parents=True)
            write_predictions(run / "evaluation" / "predictions.csv", truth, truth + rng.normal(0, noise, truth.size),
                              episode)
            (run / "summary.json").write_text(json.dumps({"steps": 10}))
    payload = variants.main(["--root", str(tmp_path), "--variant", "t", "--reference", "t", "--variant-recipe", "td",
                             "--reference-recipe", "mc", "--seeds", "0", "1", "--resamples", "200",
                             "--out", str(tmp_path / "out")])
    assert (payload["variant"], payload["reference"], payload["recipe"]) == ("t-td", "t-mc", "td vs mc")
    assert payload["results"]["id/w"]["verdict"]["spearman"] == "better" and payload["t-td_steps"] == [10, 10]


def test_budget_rule_reads_the_ood_mean_spearman_with_a_shared_bootstrap(protocol, tmp_path: Path) -> None:
    """A variant with smaller errors on every OOD world beats the reference on the OOD mean; one that is
    better on one world and as much worse on another does not; ID worlds do not count."""
    spec = importlib.util.spec_from_file_location("pretrain_budget", ROOT / "benchmarks" / "pretrain_budget.py")
    budget = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(budget)
    rng = np.random.default_rng(3)
    episode = np.repeat(np.arange(40), 4)
    truth = {w: rng.normal(0, 1, 40)[episode] + rng.normal(0, 0.2, episode.size) for w in ("a", "b", "c")}

    def variant(noise: dict[str, float]) -> list[dict]:
        return [{("id" if w == "c" else "ood", w): {"truth": truth[w], "episode": episode,
                                                   "pred": truth[w] + rng.normal(0, n, truth[w].size)}
                 for w, n in noise.items()} for _ in range(3)]

    reference = budget.ood_spearman_replicates(variant({"a": 0.8, "b": 0.8, "c": 0.8}), 300)
    better = budget.ood_spearman_replicates(variant({"a": 0.3, "b": 0.3, "c": 5.0}), 300)
    traded = budget.ood_spearman_replicates(variant({"a": 0.2, "b": 2.0, "c": 0.8}), 300)
    assert set(reference) == {("ood", "a"), ("ood", "b")} and len(reference[("ood", "a")]) == 301
    assert budget.mean_ood_spearman_difference(better, reference)["beats"]
    assert not budget.mean_ood_spearman_difference(traded, reference)["beats"]

    # core-hours: steps x the least-shared budget's step (a budget that ran beside others is slower per step)
    curve = {300: {"s_per_step": [0.6, 0.7], "steps": [300, 300]},
             4800: {"s_per_step": [1.3, 1.1], "steps": [4800, 4800]}}
    assert budget.step_cost(curve) == pytest.approx(0.65)
    assert budget.core_hours(curve[4800], budget.step_cost(curve)) == pytest.approx(4800 * 0.65 / 3600)
    assert budget.step_cost(curve, "mlp") is None  # the MLP's runs are timed whole: each keeps its own
    assert budget.core_hours(curve[4800], None) == pytest.approx(4800 * 1.2 / 3600)


@pytest.mark.slow
def test_budget_curve_runs_end_to_end_at_tiny_scale(tmp_path: Path) -> None:
    """``benchmarks/pretrain_budget.py --tiny``: two budgets of two seeds, their paired OOD comparison, the
    chosen budget by the rule, the table and the plot; a rerun with ``--report`` reads the same runs."""
    spec = importlib.util.spec_from_file_location("pretrain_budget", ROOT / "benchmarks" / "pretrain_budget.py")
    budget = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(budget)
    args = ["--tag", "smoke", "--tiny", "--budgets", "2", "4", "--seeds", "0", "1", "--root", str(tmp_path / "root"),
            "--out", str(tmp_path / "result")]
    payload = budget.main(args)
    assert payload["finished_budgets"] == [2, 4] and payload["choice"]["chosen"] in (2, 4)
    step = payload["choice"]["steps_up"][0]
    assert (step["from"], step["to"]) == (2, 4) and all(k.startswith("ood/") for k in step["ood_spearman"])
    assert (tmp_path / "result.png").stat().st_size > 1000 and "Chosen budget" in (tmp_path / "result.md").read_text()
    assert budget.main([*args, "--report"])["curve"].keys() == payload["curve"].keys()
    # the observation-MLP control's curve on the same data: pretrain-mlp runs of their own, no PICP column
    mlp = budget.main(["--critic", "mlp", *args[:1], "mlp", *args[2:-1], str(tmp_path / "mlp")])
    assert mlp["finished_budgets"] == [2, 4] and mlp["critic"] == "mlp" and mlp["choice"]["chosen"] in (2, 4)
    assert (tmp_path / "root/runs-mlp/mlp-s4-mc-hint-off-seed1/checkpoint/config.json").exists()
    assert "| picp |" not in (tmp_path / "mlp.md").read_text().splitlines()[6]
