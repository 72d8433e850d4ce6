"""``marl-vlcm critic-protocol`` (:mod:`marl_vlcm.experiments.critic_protocol`) and the jobs that read its runs,
``protocol-variants`` and ``pretrain-budget``: the seed aggregation and the pairings (fast), and the whole
runners at tiny scale (slow)."""

from __future__ import annotations

import dataclasses
import gzip
import json
from pathlib import Path

import numpy as np
import pytest

from marl_vlcm import cli
from marl_vlcm.experiments import critic_protocol, pretrain_budget
from marl_vlcm.experiments import protocol_variants as variants


@pytest.fixture(scope="module")
def protocol():
    return critic_protocol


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
    plan = protocol.CriticProtocolConfig(tiny=True, seeds=[0], hints=hints, root=str(tmp_path / "root"),
                                         out=str(tmp_path / "out"), parallel=2)
    payload = protocol.run(plan)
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
    again = protocol.run(plan)
    assert summary.stat().st_mtime_ns == stamp and again["results"] == payload["results"]
    partial = protocol.run(dataclasses.replace(plan, seeds=[0, 1], report=True))  # runs nothing; seed 1 is not run
    assert partial["results"] == payload["results"] and summary.stat().st_mtime_ns == stamp
    assert "td-hint-on-seed1" in partial["unfinished_runs"] and "td-hint-on-seed0" in partial["finished_runs"]
    assert not (tmp_path / "root/runs/td-hint-on-seed1").exists()
    if "off" in hints:  # one hint of a grid collected for both: its data are there, nothing is collected again
        off = protocol.run(dataclasses.replace(plan, hints=["off"], report=True))
        assert off["results"] == {"hint-off": payload["results"]["hint-off"]}
    assert partial["other_records"] == {}
    # another recipe in the same root: report mode reports the kept runs as they were made and names what
    # differs (the grid itself would move them aside and rerun them, never reuse them)
    variant = protocol.run(dataclasses.replace(plan, pretrain_overrides=["lr=1e-4"], report=True))
    assert set(variant["other_records"]) == set(variant["finished_runs"]) == set(payload["finished_runs"])
    assert all(keys == ["pretrain.lr"] for keys in variant["other_records"].values())
    assert "Kept runs of other settings" in (tmp_path / "out.md").read_text()
    assert summary.stat().st_mtime_ns == stamp and not list((tmp_path / "root/runs").glob("*.stale*"))


def test_protocol_variants_pair_clip_by_clip(tmp_path: Path) -> None:
    """``marl-vlcm protocol-variants``: a variant with smaller errors on the same clips is better on Spearman
    and MSE (the paired CI excludes 0); a variant equal to the reference is inside the noise; variants
    evaluated on other clips are refused."""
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
    """``variant_recipe=td reference_recipe=mc``: TD against MC runs of the same tag, labelled by recipe (on the
    command line: the job writes no config of its own, its results name the command); the reference runs are
    kept ones, their predictions compressed."""
    rng = np.random.default_rng(1)
    episode = np.repeat(np.arange(30), 4)
    truth = rng.normal(0, 1, 30)[episode]
    for recipe, noise in (("td", 0.1), ("mc", 0.9)):
        for seed in (0, 1):
            run = tmp_path / "runs-causal" / variants.run_name("t", recipe, "off", seed)
            (run / "evaluation").mkdir(parents=True)
            path = Path(write_predictions(run / "evaluation" / "predictions.csv", truth,
                                          truth + rng.normal(0, noise, truth.size), episode))
            if recipe == "mc":  # as keep-runs stores a kept run's
                path.with_name(path.name + ".gz").write_bytes(gzip.compress(path.read_bytes()))
                path.unlink()
            (run / "summary.json").write_text(json.dumps({"steps": 10}))
    cli.main(["protocol-variants", f"root={tmp_path}", "variant=t", "reference=t", "variant_recipe=td",
              "reference_recipe=mc", "seeds=[0,1]", "bootstrap_resamples=200", f"out={tmp_path / 'out'}"])
    payload = json.loads((tmp_path / "out.json").read_text())
    assert (payload["variant"], payload["reference"], payload["recipe"]) == ("t-td", "t-mc", "td vs mc")
    assert payload["results"]["id/w"]["verdict"]["spearman"] == "better" and payload["t-td_steps"] == [10, 10]
    assert payload["command"].startswith("marl-vlcm protocol-variants variant=t reference=t ")
    assert not (tmp_path / "config.yaml").exists() and (tmp_path / "out.md").is_file()


def test_budget_rule_reads_the_ood_mean_spearman_with_a_shared_bootstrap(protocol, tmp_path: Path) -> None:
    """A variant with smaller errors on every OOD world beats the reference on the OOD mean; one that is
    better on one world and as much worse on another does not; ID worlds do not count."""
    budget = pretrain_budget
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
    """``marl-vlcm pretrain-budget tiny=true``: two budgets of two seeds, their paired OOD comparison, the
    chosen budget by the rule, the table and the plot; a rerun with ``report=true`` reads the same runs."""
    budget = pretrain_budget
    curve = budget.PretrainBudgetConfig(tag="smoke", tiny=True, budgets=[2, 4], seeds=[0, 1],
                                        root=str(tmp_path / "root"), out=str(tmp_path / "result"))
    payload = budget.run(curve)
    assert payload["finished_budgets"] == [2, 4] and payload["choice"]["chosen"] in (2, 4)
    step = payload["choice"]["steps_up"][0]
    assert (step["from"], step["to"]) == (2, 4) and all(k.startswith("ood/") for k in step["ood_spearman"])
    assert (tmp_path / "result.png").stat().st_size > 1000 and "Chosen budget" in (tmp_path / "result.md").read_text()
    assert budget.run(dataclasses.replace(curve, report=True))["curve"].keys() == payload["curve"].keys()
    # the observation-MLP control's curve on the same data: pretrain-mlp runs of their own, no PICP column
    mlp = budget.run(dataclasses.replace(curve, critic="mlp", tag="mlp", out=str(tmp_path / "mlp")))
    assert mlp["finished_budgets"] == [2, 4] and mlp["critic"] == "mlp" and mlp["choice"]["chosen"] in (2, 4)
    assert (tmp_path / "root/runs-mlp/mlp-s4-mc-hint-off-seed1/checkpoint/config.json").exists()
    assert "| picp |" not in (tmp_path / "mlp.md").read_text().splitlines()[6]


def test_the_protocol_reads_its_split_presets_under_the_cli_and_collects_nothing_in_report_mode(
        tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """``marl-vlcm critic-protocol report=true`` on a root with no data and no runs: the plan's split presets are
    composed inside the running CLI (Hydra already initialized), nothing is collected or written, and the error
    says that no run is finished; a setting out of its choices is refused before that."""
    root = tmp_path / "root"
    with pytest.raises(SystemExit, match="no run of this plan is finished yet"):
        cli.main(["critic-protocol", "tiny=true", f"root={root}", "hints=[on]", "report=true"])
    assert not root.exists() or not any(root.rglob("*.json"))
    capsys.readouterr()
    with pytest.raises(SystemExit):
        cli.main(["critic-protocol", "recipes=[td,xx]", f"root={root}"])
    assert "recipes=['td', 'xx'] is invalid; valid: a list of td, mc" in capsys.readouterr().err


def test_the_scale_fills_only_the_settings_left_unset() -> None:
    """``tiny=true`` takes the tiny scale for what the plan leaves ``None`` (a budget given stays, even the full
    scale's 300), puts the tiny pretrain overrides first, and names the results after the plan."""
    plan = critic_protocol.scaled(critic_protocol.CriticProtocolConfig(tiny=True, steps=300,
                                                                       pretrain_overrides=["lr=1"]))
    assert (plan.steps, plan.seeds, plan.split_id, plan.max_steps) == (300, [0, 1], "tiny-id", 12)
    assert plan.pretrain_overrides == [*critic_protocol.TINY_PRETRAIN, "lr=1"]
    full = critic_protocol.scaled(critic_protocol.CriticProtocolConfig(clips_kind="causal", tag="t", threads=0))
    assert (full.steps, full.seeds, full.max_steps, full.threads) == (300, [0, 1, 2], None, None)
    assert full.out.endswith("benchmarks/results/critic_protocol_causal_t")
    assert pretrain_budget.reused_tags(["300:a", "600=b"]) == {"300": "a", "600": "b"}


def test_a_runs_configs_follow_its_seed_budget_and_data() -> None:
    """Each run's pretrain config is composed once from the recipe and then takes the run's own settings, its
    clip stream's seed (an interpolation of ``seed``) included; its evaluation reads the run's checkpoint."""
    args = critic_protocol.scaled(critic_protocol.CriticProtocolConfig(tiny=True, seeds=[0]))
    data = {"train": ["t"], "calib": ["c"], "test-id": ["i"], "test-ood": ["o"]}
    run = critic_protocol.run_config(args, "mc", "on", 3, data, Path("/runs/mc-seed3"))
    pretrain, evaluate = run["pretrain"], run["evaluate"]
    assert (run["job"], pretrain.seed, pretrain.data.clip.seed, pretrain.steps) == ("pretrain", 3, 3, 2)
    assert (pretrain.target, pretrain.data.train, pretrain.run_dir) == ("mc", ["t"], "/runs/mc-seed3")
    assert (evaluate.checkpoint, evaluate.splits) == ("/runs/mc-seed3/checkpoint", {"id": ["i"], "ood": ["o"]})
