"""The language study: constraint splits and obeying / blind levels; rewards decomposed by constraint in the
shards, counterfactual returns, check-data's decomposition check; evaluate-critic's prompt swap; the
ablation switches (one constant prompt, the MLP with a one-hot constraint code)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

from marl_vlcm.envs.offroad.constraints import CONSTRAINT_NAMES, CONSTRAINTS
from marl_vlcm.jobs import collect

from conftest import fails

HELD_OUT = "keep_out_west"


def _compose(split: str):
    from hydra import compose, initialize_config_module

    collect.register_configs()
    with initialize_config_module(config_module="marl_vlcm.conf", version_base="1.3"):
        return OmegaConf.to_object(compose("collect", overrides=[f"split={split}", "seed=3"]))


@pytest.mark.parametrize("split", ["id-lang", "ood-lang", "heldout-lang"])
def test_language_splits(split: str) -> None:
    """id-lang: terrains 0 and 1 x every variant but the held-out one; ood-lang: terrain 7 x every variant;
    heldout-lang: the held-out variant; hint off everywhere; each expert level obeying and blind; the -test
    presets are the same worlds with 100 episodes each."""
    from marl_vlcm.envs import make_config

    cfg, test = _compose(split), _compose(f"{split}-test")
    worlds = {(w.overrides["terrain_seed"], w.overrides["constraint"]) for w in cfg.worlds}
    expected = {"id-lang": {(t, c) for t in (0, 1) for c in CONSTRAINT_NAMES if c != HELD_OUT},
                "ood-lang": {(7, c) for c in CONSTRAINT_NAMES},
                "heldout-lang": {(0, HELD_OUT), (1, HELD_OUT)}}[split]
    assert worlds == expected and len(cfg.worlds) == len(expected)
    assert all(w.overrides["planner_hint"] is False for w in cfg.worlds)
    for entry in cfg.worlds:
        make_config(entry.env, **entry.overrides)
    experts = [lv for lv in cfg.levels if lv.kind == "expert"]
    knobs = lambda lv: (lv.action_noise, lv.epsilon, lv.miss_goal_prob, lv.collision_prob)  # noqa: E731
    obeying = {knobs(lv) for lv in experts if lv.obey_constraint}
    blind = {knobs(lv) for lv in experts if not lv.obey_constraint}
    assert obeying == blind and len(obeying) == 4
    assert cfg.episodes == collect.CollectConfig.episodes and test.episodes == 100
    assert [(w.name, w.overrides) for w in test.worlds] == [(w.name, w.overrides) for w in cfg.worlds]
    assert test.out_dir == f"runs/data/{split}-test-seed3" and cfg.out_dir == f"runs/data/{split}-seed3"


def test_blind_levels_keep_the_stamps_of_older_collections() -> None:
    """A level that obeys (the default) fingerprints as before the knob existed; a blind one says so."""
    assert "obey_constraint" not in collect.level_fingerprint(collect.LevelConfig("expert"))
    assert collect.level_fingerprint(collect.LevelConfig("blind", obey_constraint=False))["obey_constraint"] is False


# --- decomposed rewards, counterfactual returns, check-data, prompt swap, ablation switches -----------------

WORLDS = {"keep-north": "keep_out_north", "stay-close": "stay_close"}
GAMMA = 0.99


@pytest.fixture(scope="module")
def lang_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two tiny constrained worlds, each with an obeying and a blind expert level (and random)."""
    out = tmp_path_factory.mktemp("lang-data")
    worlds = [{"env": "offroad-2ag", "name": name, "overrides": {"map_size": 24, "constraint": constraint,
                                                                 "planner_hint": False}}
              for name, constraint in WORLDS.items()]
    levels = [{"name": "random", "kind": "random"}, {"name": "expert"},
              {"name": "expert-blind", "obey_constraint": False}]
    settings = {"out_dir": str(out), "episodes": 4, "episodes_per_shard": 2, "pilot_episodes": 0, "max_steps": 14,
                "worlds": worlds, "levels": levels}
    collect.run(OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(collect.CollectConfig), settings)))
    return out


def _episodes(directory: Path) -> list:
    from marl_vlcm.data import ClipConfig, ClipDataset

    dataset = ClipDataset(str(directory), ClipConfig(frames=False, bootstrap=False, shuffle_buffer=0))
    return [episode for _, episode in dataset.episodes()]


def test_relabelled_clips_carry_another_constraints_prompt_and_exact_returns(lang_data: Path) -> None:
    """``relabel=true``: each clip takes a constraint of its family but the excluded one, with its prompt and
    its exact return; only a clip that keeps the episode's own constraint keeps its level."""
    from marl_vlcm.data import ClipConfig
    from marl_vlcm.data.clips import episode_clips
    from marl_vlcm.data.counterfactual import clip_return, constraint_family, prompt_under

    cfg = ClipConfig(convention="causal", frames=False, bootstrap=False, clips_per_episode=14, relabel=True,
                     relabel_exclude=["keep_out_west"], gamma=GAMMA)
    drawn = set()
    for episode in _episodes(lang_data / "keep-north"):
        prompts = {prompt_under(episode, c): c for c in constraint_family(episode)}
        for clip in episode_clips(episode, cfg, anchor_seed=1):
            constraint = prompts[clip["prompt"]]
            drawn.add(constraint)
            assert float(clip["mc_return"]) == pytest.approx(clip_return(episode, int(clip["anchor"]), constraint,
                                                                         GAMMA), abs=1e-4)
            assert (clip["level"] == episode.meta["level"]) == (constraint == "keep_out_north")
    assert "keep_out_west" not in drawn and len(drawn) >= 4
    plain = episode_clips(episode, ClipConfig(convention="causal", frames=False, bootstrap=False, gamma=GAMMA), 1)
    assert {clip["prompt"] for clip in plain} == {episode.meta["prompt"]}


def test_shards_store_rewards_decomposed_by_constraint_exactly(lang_data: Path) -> None:
    """Replaying an episode's actions in the same world under each other constraint earns exactly the
    counterfactual rewards the shard's decomposition gives (the trajectory does not depend on it)."""
    from marl_vlcm.data.counterfactual import constraint_family, constraint_rewards, decomposition_error, prompt_under
    from marl_vlcm.envs import make

    for name, constraint in WORLDS.items():
        for episode in _episodes(lang_data / name):
            assert episode.reward_terms.shape == (2, episode.steps, len(CONSTRAINT_NAMES))
            assert constraint_family(episode) == list(CONSTRAINT_NAMES) and decomposition_error(episode) is None
            np.testing.assert_allclose(constraint_rewards(episode, constraint), episode.rewards, atol=1e-5)
            assert prompt_under(episode, constraint) == episode.meta["prompt"]
            for other in ("none", "avoid_rough", "keep_out_east", "stay_close"):
                world = make("offroad-2ag", map_size=24, max_steps=14, constraint=other, planner_hint=False,
                             resolution=64)
                world.reset(seed=episode.meta["seed"])
                assert world.prompt == prompt_under(episode, other)
                replayed = [list(world.step(dict(zip(world.possible_agents, a)))[1].values()) for a in episode.actions]
                np.testing.assert_allclose(constraint_rewards(episode, other), np.asarray(replayed).T, atol=1e-5)


def test_clip_return_under_a_prompt(lang_data: Path) -> None:
    from marl_vlcm.data import discounted_returns
    from marl_vlcm.data.counterfactual import clip_return, discounted_returns_under, team_rewards_under

    episode = _episodes(lang_data / "keep-north")[0]
    recorded = discounted_returns(episode.team_rewards(), GAMMA)
    for t in (0, 5):
        assert clip_return(episode, t, "keep_out_north", GAMMA) == pytest.approx(recorded[t], abs=1e-4)
        free = team_rewards_under(episode, "none")[t:t + 3]
        assert clip_return(episode, t, "none", GAMMA, horizon=3) == pytest.approx(
            free[0] + GAMMA * free[1] + GAMMA ** 2 * free[2])
    assert discounted_returns_under(episode, "none", GAMMA)[0] == pytest.approx(clip_return(episode, 0, "none", GAMMA))
    with pytest.raises(ValueError, match="constraint='fly' is invalid.*valid choices: none, avoid_rough"):
        clip_return(episode, 0, "fly", GAMMA)


def _rewrite_first_sample(directory: Path, change) -> None:
    """Rewrite shard 0's first episode through ``change`` and update the manifest's checksums, so that only
    the content check can catch it."""
    import json

    from marl_vlcm.data import decode_episode, encode_episode, read_samples, sample_digest, sha256, write_shard

    manifest = json.loads((directory / "manifest.json").read_text())
    entry = manifest["shards"][0]
    path = directory / entry["name"]
    samples = list(read_samples(str(path)))
    episode = decode_episode(samples[0], str(path))
    change(episode)
    samples[0] = encode_episode(samples[0]["__key__"], episode)
    write_shard(str(path), samples)
    entry.update(bytes=path.stat().st_size, sha256=sha256(str(path)),
                 sample_sha256={s["__key__"]: sample_digest(s) for s in samples})
    (directory / "manifest.json").write_text(json.dumps(manifest))


def test_check_data_verifies_the_decomposition(lang_data: Path, tmp_path: Path) -> None:
    import shutil

    from marl_vlcm.data import DataError
    from marl_vlcm.jobs.check_data import check_dataset

    report = check_dataset(lang_data / "keep-north")
    assert report["decomposed_rewards"] == report["samples"] == 4
    bad = tmp_path / "bad"
    shutil.copytree(lang_data / "keep-north", bad)

    def tamper(episode) -> None:
        episode.reward_terms[1, 3, 0] += 0.5  # agent 1, step 3, base term

    _rewrite_first_sample(bad, tamper)
    with pytest.raises(DataError, match=r"shard .*shard-00000\.tar: sample '.*-E000000' \(episode 0\): the reward "
                                        r"terms \(base \+ keep_out_north\) do not sum to the recorded reward: agent 1, "
                                        r"step 3"):
        check_dataset(bad)


def _save_untrained_vlcm(directory: Path, **card) -> Path:
    """A tiny, untrained VLCM checkpoint: its values mean nothing; the prompt-swap bookkeeping is tested."""
    import torch

    from marl_vlcm.critics.vlcm.model import VisionLanguageCritic, VlcmModelConfig, save_critic

    torch.manual_seed(0)
    model = VisionLanguageCritic(VlcmModelConfig(gat_hidden=32, gat_heads=2)).eval()
    return save_critic(directory, model, {"convention": "causal", "horizon": 4, "gamma": GAMMA, "actions": "previous",
                                          "target": "mc", "step": 0, "coverage": 0.9, "worlds": ["offroad-2ag"],
                                          "data": {"train": [], "calibration": []}, "recipe": {}, **card})


def _evaluate(checkpoint: Path, data: Path, run_dir: Path) -> dict:
    import json

    from marl_vlcm import cli

    cli.main(["evaluate-critic", f"checkpoint={checkpoint}", f"splits={{id: [{data}], ood: [{data / 'keep-north'}]}}",
              "clips=6", "adapt_episodes=[]", "bootstrap_resamples=50", "prompt_swap=true", f"run_dir={run_dir}"])
    return json.loads((run_dir / "evaluation.json").read_text())


def _swap_rows(run_dir: Path) -> list[dict]:
    import csv

    return list(csv.DictReader((run_dir / "prompt_swap.csv").open()))


def test_prompt_swap_bookkeeping(lang_data: Path, tmp_path: Path) -> None:
    """Every test clip valued under its family's 7 prompts and an empty one; the truths are the exact
    counterfactual returns; the figures come per world and per kind, with bootstrap intervals."""
    from marl_vlcm.data.counterfactual import discounted_returns_under
    from marl_vlcm.jobs.prompt_swap import METRICS

    results = _evaluate(_save_untrained_vlcm(tmp_path / "ckpt"), lang_data, tmp_path / "eval")
    swap = results["splits"]["id"]["prompt_swap"]
    assert set(swap["worlds"]) == set(WORLDS) and set(swap["kinds"]) == {"keep_out", "stay_close"}
    assert set(results["splits"]["ood"]["prompt_swap"]["worlds"]) == {"keep-north"}
    groups = [(CONSTRAINTS[WORLDS[n]].kind, g) for n, g in swap["worlds"].items()] + list(swap["kinds"].items())
    for kind, group in groups:
        assert group["clips"] == 6  # clips=6 per world, one world per kind here
        assert group["swapped"] == group["clips"] * (len(CONSTRAINT_NAMES) - 1)
        for metric in METRICS:
            if metric.startswith("within_") and kind == "stay_close":  # no other variant of its kind to swap to
                assert np.isnan(group[metric]), metric
                continue
            assert np.isfinite(group[metric]) and len(group["ci"][metric]) == 2, metric
        lo, hi = group["ci"]["swap_mse"]
        assert lo <= group["swap_mse"] <= hi
    rows = [r for r in _swap_rows(tmp_path / "eval") if r["split"] == "id"]
    assert len(rows) == 12 * (len(CONSTRAINT_NAMES) + 1)
    returns = {(name, e.meta["episode"]): {c: discounted_returns_under(e, c, GAMMA) for c in CONSTRAINT_NAMES}
               for name in WORLDS for e in _episodes(lang_data / name)}
    anchors = {}
    for row in rows:
        assert row["true_constraint"] == WORLDS[row["world"]]
        if row["constraint"] == "empty":
            continue
        table = returns[(row["world"], int(row["episode"]))][row["constraint"]]
        # the anchor is the step whose counterfactual returns match the row's truths (exact, to float32 csv)
        anchors.setdefault((row["world"], row["clip"]), set()).add(
            tuple(np.flatnonzero(np.isclose(table, float(row["truth"]), rtol=1e-5, atol=1e-5))))
    assert all(set.intersection(*map(set, steps)) for steps in anchors.values())
    assert "Prompt swap" in (tmp_path / "eval" / "table.md").read_text()


def test_paraphrases_value_each_clip_under_every_phrasing(lang_data: Path, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture) -> None:
    """``prompt_file=``: every prompt-swap clip is also valued under each phrasing of each constraint of its
    family (its clause replaced in the world's prompt); the canonical figures are those of a run without it,
    and the paraphrase figures come per split with CIs and per phrasing."""
    from marl_vlcm import cli
    from marl_vlcm.jobs.prompt_swap import METRICS

    checkpoint = _save_untrained_vlcm(tmp_path / "ckpt")
    phrasings = {"keep_out_north": ["avoiding the top half of the field."], "stay_close": ["staying near a friend.",
                                                                                            "never wandering off."]}
    prompt_file = tmp_path / "paraphrases.yaml"
    prompt_file.write_text(OmegaConf.to_yaml(phrasings))
    plain = _evaluate(checkpoint, lang_data, tmp_path / "plain")
    cli.main(["evaluate-critic", f"checkpoint={checkpoint}", f"splits={{id: [{lang_data}], ood: []}}", "clips=6",
              "adapt_episodes=[]", "bootstrap_resamples=50", "prompt_swap=true", f"prompt_file={prompt_file}",
              f"run_dir={tmp_path / 'para'}"])
    results = json.loads((tmp_path / "para" / "evaluation.json").read_text())
    for group in ("worlds", "kinds"):  # the same values (to float error: the paraphrase rows batch differently)
        for name, figures in plain["splits"]["id"]["prompt_swap"][group].items():
            got = results["splits"]["id"]["prompt_swap"][group][name]
            assert {k: got[k] for k in METRICS} == pytest.approx({k: figures[k] for k in METRICS}, rel=1e-5,
                                                                  nan_ok=True)
    para = results["splits"]["id"]["paraphrases"]
    assert {(p["constraint"], p["text"]) for p in para["phrasings"]} == {(c, t) for c, ts in phrasings.items()
                                                                         for t in ts}
    assert all(p["clips"] == 12 for p in para["phrasings"])  # both worlds' families hold both constraints
    assert para["paraphrase_gap"] == pytest.approx(para["paraphrase_swap_spearman"] - para["swap_spearman"])
    rows = [r for r in _swap_rows(tmp_path / "para") if r["split"] == "id"]
    assert len(rows) == 12 * (len(CONSTRAINT_NAMES) + 1 + 3)
    assert "Paraphrases (ID)" in (tmp_path / "para" / "table.md").read_text()
    bad = tmp_path / "bad.yaml"
    bad.write_text("keep_out_up: [go away]\n")
    fails(["evaluate-critic", f"checkpoint={checkpoint}", "prompt_swap=true", f"prompt_file={bad}"], capsys,
          "constraint 'keep_out_up' is invalid; valid: none, avoid_rough")


def test_the_development_paraphrases_are_unseen_in_pretraining() -> None:
    """The shipped paraphrase set phrases every constraint, in words that no world's prompt (what pretraining
    reads) and not the tiny tokenizer's corpus contain."""
    from importlib.resources import files

    from marl_vlcm.critics.vlcm.backbones import tiny_corpus
    from marl_vlcm.envs.offroad.constraints import clause
    from marl_vlcm.jobs.prompt_swap import read_paraphrases

    path = files("marl_vlcm.conf") / "paraphrases" / "dev.yaml"
    phrasings = read_paraphrases(str(path))
    assert set(phrasings) == set(CONSTRAINT_NAMES)
    seen = "\n".join(tiny_corpus() + [clause(c) for c in CONSTRAINT_NAMES])
    for constraint, texts in phrasings.items():
        for text in texts:
            assert text not in seen and text.rstrip(".") not in seen, (constraint, text)


def test_constant_prompt_removes_the_language(lang_data: Path, tmp_path: Path) -> None:
    """A checkpoint pretrained with one constant prompt is valued with it whatever the clip's prompt: the
    swap moves nothing."""
    results = _evaluate(_save_untrained_vlcm(tmp_path / "ckpt", constant_prompt="Drive."), lang_data, tmp_path / "eval")
    assert results["splits"]["id"]["prompt_swap"]["worlds"]["keep-north"]["empty_shift"] == 0.0
    by_clip: dict[tuple, set] = {}
    for row in _swap_rows(tmp_path / "eval"):
        by_clip.setdefault((row["split"], row["world"], row["clip"]), set()).add(row["value"])
    assert all(len(values) == 1 for values in by_clip.values())


def test_pretrain_with_a_constant_prompt(lang_data: Path, tmp_path: Path) -> None:
    from marl_vlcm import cli
    from marl_vlcm.critics.checkpoint import read_card
    from marl_vlcm.data import ClipConfig, ClipDataset, dataset_dirs

    config = ClipConfig(horizon=4, clips_per_episode=1, shuffle_buffer=0, frames=False, bootstrap=False,
                        constant_prompt="Drive.")
    clips = list(ClipDataset(dataset_dirs([str(lang_data)]), config))
    assert clips and {c["prompt"] for c in clips} == {"Drive."}
    run = tmp_path / "pretrain"
    cli.main(["pretrain", f"data.train=[{lang_data}]", f"run_dir={run}", "steps=1", "data.clip.horizon=4",
              "data.clip.clips_per_episode=2", "data.clip.shuffle_buffer=4", "data.workers=0", "batch_size=2",
              "micro_batch=2", "model.gat_hidden=32", "model.gat_heads=2", "logger.wandb=false", "warmup_steps=1",
              "stats_clips=4", "data.clip.constant_prompt=Drive."])
    assert read_card(run / "checkpoint")["constant_prompt"] == "Drive."


@pytest.mark.parametrize("code", [False, True])
def test_mlp_control_with_and_without_the_constraint_code(lang_data: Path, tmp_path: Path, code: bool) -> None:
    """``pretrain critic=mlp constraint_code=true`` reads the one-hot code of the prompt's constraint: swapping the
    prompt moves its values; without the code the values ignore the prompt."""
    import json

    from marl_vlcm import cli

    run = tmp_path / "mlp"
    cli.main(["pretrain", "critic=mlp", f"data=[{lang_data}]", "target=mc", "steps=20", "batch_size=16",
              "critic.hidden=[16,16]", f"run_dir={run}", f"constraint_code={str(code).lower()}"])
    config = json.loads((run / "checkpoint" / "config.json").read_text())
    assert config["constraints"] == (list(CONSTRAINT_NAMES) if code else [])
    results = _evaluate(run / "checkpoint", lang_data, tmp_path / "eval")
    assert results["critic"] == "mlp" and results["kind"] == "mlp-observations" + ("+constraint-code" if code else "")
    by_clip: dict[tuple, set] = {}
    for row in _swap_rows(tmp_path / "eval"):
        by_clip.setdefault((row["split"], row["world"], row["clip"]), set()).add(row["value"])
    assert all((len(values) > 1) == code for values in by_clip.values())


def test_language_report_pairs_the_critics_on_one_bootstrap(tmp_path: Path) -> None:
    """``marl-vlcm language-report``: a critic whose value follows the counterfactual return under every
    prompt beats one that ignores the prompt on sign agreement; each seed is scored alone and the figures
    averaged over seeds."""
    from marl_vlcm.experiments import language_report as report
    rng = np.random.default_rng(0)
    prompts = ("none", "avoid_rough", "keep_out_north", "")
    clips = [(w, c, c // 2, rng.normal(0, 1), rng.normal(0, 1, 3)) for w in ("t7", "t7-avoid-rough") for c in range(40)]

    def write(critic: str, seed: int, follows: bool) -> None:
        lines = ["split,world,clip,episode,constraint,true_constraint,value,truth"]
        for world, clip, episode, base, penalties in clips:
            true = "avoid_rough" if world.endswith("rough") else "none"
            for k, prompt in enumerate(prompts):
                truth = base + (penalties[k] if prompt and k else 0.0) if prompt else float("nan")
                value = (truth if follows and prompt else base + 0.1 * rng.normal()) + 0.05 * rng.normal()
                lines.append(f"ood,{world},{clip},{episode},{prompt or 'empty'},{true},{value:.6g},{truth:.6g}")
        out = tmp_path / critic / f"seed{seed}" / "evaluation"
        out.mkdir(parents=True)
        (out / "prompt_swap.csv").write_text("\n".join(lines) + "\n")

    for seed in (0, 1):
        write("vlcm", seed, follows=True)
        write("constant", seed, follows=False)
    payload = report.run(report.LanguageReportConfig(root=str(tmp_path), seeds=[0, 1], critics=["vlcm", "constant"],
                                                     bootstrap_resamples=200, out=str(tmp_path / "report")))
    groups = payload["splits"]["ood"]
    assert set(groups) == {"avoid_rough", "none", "all"} and groups["all"]["clips"] == 80
    difference = groups["all"]["differences"]["vlcm-constant"]
    assert difference["sign_agreement"]["verdict"] == "better" and difference["swap_mse"]["verdict"] == "better"
    vlcm = groups["all"]["critics"]["vlcm"]
    assert vlcm["sign_agreement"]["value"] > 0.9 and len(vlcm["per_seed"]) == 2
    assert vlcm["swap_mse"]["value"] == pytest.approx(np.mean([s["swap_mse"] for s in vlcm["per_seed"]]))
    assert (tmp_path / "report.md").read_text().startswith("# Language ablations")
    assert (tmp_path / "report.png").stat().st_size > 0


def test_the_ablations_configs_are_those_of_the_kept_runs() -> None:
    """``language-ablations`` builds each critic's pretraining as its kept run under ``benchmarks/runs/language``
    was made (the VLCMs' ``model.mode`` now says ``model.adapters``), so the job keeps those runs."""
    import dataclasses
    import json

    from marl_vlcm.checkpoint import flatten
    from marl_vlcm.experiments.language_ablations import LanguageAblationsConfig, critic_configs

    kept_root = Path(__file__).resolve().parents[1] / "benchmarks" / "runs" / "language"
    for critic, job in (("vlcm", "pretrain"), ("constant", "pretrain"), ("mlp-code", "pretrain-mlp")):
        built_job, pretrain, _, evaluate = critic_configs(LanguageAblationsConfig(), Path("runs/language"), critic, 0)
        built = flatten({k: v for k, v in json.loads(json.dumps(dataclasses.asdict(pretrain))).items()
                         if k != "defaults"})
        kept = flatten(OmegaConf.to_container(OmegaConf.load(kept_root / critic / "seed0" / "config.yaml")))
        differ = {k for k, v in built.items() if kept.get(k, "<absent>") != v} - {"resume"}
        # the modular parts' fields came later, at defaults that are the model those runs have (its own parts)
        parts = {"model.vision", "model.vision_resolution", "model.vision_cut", "model.vision_tokens", "model.text",
                 "model.film", "model.film_obs"}
        # and hindsight relabelling, off: those runs' clips keep their own prompts
        relabel = {"data.clip.relabel": False, "data.clip.relabel_exclude": []}
        if job == "pretrain":
            assert parts <= differ and not any(k in kept for k in parts)
            assert (built["model.vision"], built["model.text"], built["model.film"], built["model.film_obs"]) == (
                "backbone", "backbone", False, False)
            assert {k: built[k] for k in relabel} == relabel and not any(k in kept for k in relabel)
            differ -= parts | set(relabel)
            assert differ == {"model.adapters", "model.mode"} and kept["model.mode"] == built["model.adapters"]
        else:  # like= fills the target, gamma and horizon from the vlcm card when the job runs
            assert built["like"] == kept["like"] and built["constraint_code"] is kept["constraint_code"] is True
        assert built_job == job and evaluate.prompt_swap and set(evaluate.splits) == {"id", "ood", "heldout"}


@pytest.mark.slow
def test_language_ablations_run_end_to_end_at_tiny_scale(tmp_path: Path) -> None:
    """Every stage at a minutes-long scale (not for results): the four critics of one seed, their prompt-swap
    evaluations and the report; a rerun runs nothing again."""
    from marl_vlcm import cli

    tiny = ["seeds=[0]", "steps=2", "mlp_steps=2", "train_episodes=9", "calib_episodes=9", "test_episodes=9",
            "clips=4", "bootstrap_resamples=20", "collect_overrides=['max_steps=10','pilot_episodes=0']",
            "pretrain_overrides=['model.gat_hidden=32','model.gat_heads=2','batch_size=4','micro_batch=2',"
            "'data.workers=0','stats_clips=8','warmup_steps=1','data.clip.horizon=6']", f"root={tmp_path / 'root'}",
            f"out={tmp_path / 'report'}"]
    with pytest.raises(SystemExit):  # too few episodes for id-lang's 9 levels: refused before any collection
        cli.main(["language-ablations", *tiny, "train_episodes=6"])
    assert not (tmp_path / "root" / "data").exists()
    cli.main(["language-ablations", *tiny])
    report = json.loads((tmp_path / "report.json").read_text())
    assert set(report["splits"]) == {"id", "ood", "heldout"}
    summary = tmp_path / "root" / "mlp-code" / "seed0" / "summary.json"
    stamp = summary.stat().st_mtime_ns
    cli.main(["language-ablations", *tiny, "report=true"])
    assert summary.stat().st_mtime_ns == stamp
