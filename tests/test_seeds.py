"""Several runs in one process (:mod:`marl_vlcm.algorithms.seeds`): each run's random stream, and stacked
actors that act for their blocks as each actor alone does."""

from __future__ import annotations

import json
import re
import signal

import pytest
import torch
import yaml
from torchrl.envs.utils import ExplorationType, set_exploration_type

from marl_vlcm.algorithms.actor import ActorConfig, make_actor
from marl_vlcm.algorithms.seeds import SeedStreams, StackedActor
from marl_vlcm.envs.torchrl_env import make_train_env
from marl_vlcm.keys import ACTION, AGENTS

SEEDS = [3, 11, 5]


def test_interleaved_streams_draw_what_each_seed_draws_alone() -> None:
    streams = SeedStreams.of_seeds(SEEDS)
    torch.manual_seed(99)
    before = torch.rand(1)
    drawn = {k: [] for k in range(len(SEEDS))}
    for _ in range(3):
        for k in range(len(SEEDS)):
            with streams.run(k):
                drawn[k].append(torch.rand(4))
    after = torch.rand(1)
    torch.manual_seed(99)
    assert torch.equal(torch.cat([before, after]), torch.rand(2))  # the caller's stream went on as if alone
    for k, seed in enumerate(SEEDS):
        torch.manual_seed(seed)
        assert torch.equal(torch.cat(drawn[k]), torch.rand(12))


@pytest.mark.parametrize("world", ["offroad-3ag", "rware-tiny-2ag"])
def test_stacked_actors_act_for_their_blocks_as_each_actor_alone(world: str) -> None:
    n = 4
    env = make_train_env(world, len(SEEDS) * n, seed=SEEDS)
    actors = []
    for seed in SEEDS:
        torch.manual_seed(seed)
        actors.append(make_actor(ActorConfig(hidden=[32, 32]), env))
    stacked = StackedActor(actors, SeedStreams.of_seeds([s + 100 for s in SEEDS]))
    td = env.reset()
    with set_exploration_type(ExplorationType.RANDOM):
        out = stacked(td.clone())
        for k, (seed, actor) in enumerate(zip(SEEDS, actors)):
            torch.manual_seed(seed + 100)
            alone = actor(td[k * n:(k + 1) * n].clone())
            block = out[k * n:(k + 1) * n]
            for key in (ACTION, (AGENTS, "action_log_prob")):
                torch.testing.assert_close(block[key], alone[key], rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="cannot be split into 3 runs"):
        stacked(td[:5].clone())


def small_trainers(tmp_path, seeds, world: str = "offroad-3ag", *overrides: str):
    from marl_vlcm import configs
    from marl_vlcm.jobs.train import Trainer

    out = []
    for seed in seeds:
        node, _ = configs.compose("train", [f"env={world}", f"seed={seed}", f"run_dir={tmp_path / str(seed)}",
                                            "env.num_envs=8", "frames_per_batch=400", "algorithm.minibatches=2",
                                            "algorithm.epochs=2", "actor.hidden=[32,32]", "critic.hidden=[32,32]",
                                            "logger.wandb=false", "eval.episodes=0", *overrides])
        out.append(Trainer(configs.merged(node, {})))
    return out


@pytest.mark.parametrize("world", ["offroad-3ag", "rware-tiny-2ag"])
def test_a_stacked_update_is_each_learners_own_update(tmp_path, world: str) -> None:
    """One update of 3 stacked learners gives each learner's losses, gradient norms, parameters and PopArt
    statistics of its update alone, to 1e-5 relative (the vmapped matmuls may sum in another order), with
    every step's gradients clipped."""

    from marl_vlcm.algorithms.seeds import StackedMappo

    # a gradient-norm bound every step exceeds, so that the clipping is each learner's own
    overrides = ["algorithm.max_grad_norm=0.05"] + (["algorithm.entropy_coef=0"] if world.startswith("offroad") else [])
    trainers = small_trainers(tmp_path / "alone", SEEDS, world, *overrides)
    twins = small_trainers(tmp_path / "together", SEEDS, world, *overrides)  # the same learners, built again
    batches = []
    for trainer in trainers:
        batch = trainer._collect()
        trainer.learner.advantages(batch)
        batches.append(batch)
    stacked = StackedMappo([t.learner for t in twins])
    together = stacked.update([b.clone() for b in batches], [torch.Generator().manual_seed(s) for s in SEEDS])
    stacked.sync()
    for k, (trainer, batch) in enumerate(zip(trainers, batches)):
        alone = trainer.learner.update(batch, torch.Generator().manual_seed(SEEDS[k]))
        assert alone.keys() == together[k].keys() and alone["actor_grad_norm"] > 0.05
        for key, value in alone.items():
            assert together[k][key] == pytest.approx(value, rel=1e-5, abs=1e-7), key
        mine = dict(stacked.learners[k].state_dict())
        for name, tensor in trainer.learner.state_dict().items():
            torch.testing.assert_close(mine[name], tensor, rtol=1e-5, atol=1e-7, msg=name)


def test_learners_whose_loss_draws_random_numbers_are_refused(tmp_path) -> None:
    from marl_vlcm.algorithms.seeds import StackedMappo

    trainers = small_trainers(tmp_path, SEEDS[:2], "offroad-3ag", "algorithm.entropy_coef=0.01")
    with pytest.raises(ValueError, match="algorithm.entropy_coef=0.01 with TanhNormal actions"):
        StackedMappo([t.learner for t in trainers])


def train_configs(tmp_path, seeds, *overrides: str, world: str = "offroad-3ag"):
    from marl_vlcm import configs

    out = []
    for seed in seeds:
        node, _ = configs.compose("train", [
            f"env={world}", f"seed={seed}", f"run_dir={tmp_path / f'seed{seed}'}", "env.num_envs=8",
            "frames_per_batch=400", "total_frames=800", "algorithm.minibatches=2", "algorithm.epochs=2",
            "algorithm.entropy_coef=0", "actor.hidden=[32,32]", "critic.hidden=[32,32]", "logger.wandb=false",
            "eval.episodes=2", "eval.sampled=true", "eval.video=false", "env.max_steps=30", *overrides])
        out.append(configs.merged(node, {}))
    return out


@pytest.mark.parametrize("world", ["offroad-3ag", pytest.param("rware-tiny-2ag", marks=pytest.mark.slow)])
def test_seeds_trained_in_one_process_are_the_runs_alone(tmp_path, world: str) -> None:
    """Three seeds trained together for two iterations: each seed's first iteration (its losses, gradient norms,
    value quality and episodes), its parameters and optimizer state after it are its run's alone, to 1e-5
    relative (later iterations may part by the floating-point order of the vmapped sums only), and its random
    stream is its run's exactly, through the evaluation (of sampled actions too) that ends the run."""
    from marl_vlcm.checkpoint import load_checkpoint
    from marl_vlcm.jobs.train import StackedTrainer, Trainer

    kept = ("keep_checkpoints=true", "checkpoint_every=1")
    together = StackedTrainer(train_configs(tmp_path / "together", SEEDS, *kept, world=world)).train()
    for k, cfg in enumerate(train_configs(tmp_path / "alone", SEEDS, *kept, world=world)):
        alone = Trainer(cfg).train()
        first, mine = alone["curve"][0], together[k]["curve"][0]
        assert first.keys() == mine.keys() and len(together[k]["curve"]) == 2
        for key in first:
            if not key.startswith("time/"):
                assert mine[key] == pytest.approx(first[key], rel=1e-5, abs=1e-6), key
        runs = [tmp_path / side / f"seed{cfg.seed}" / "checkpoints" for side in ("together", "alone")]
        ours, theirs = (load_checkpoint(run / "frames_0000000400.pt") for run in runs)
        for name, tensor in theirs["learner"].items():
            torch.testing.assert_close(ours["learner"][name], tensor, rtol=1e-5, atol=1e-6, msg=name)
        for i, state in theirs["optimizer"]["state"].items():
            for key, value in state.items():
                torch.testing.assert_close(ours["optimizer"]["state"][i][key], value, rtol=1e-5, atol=1e-6)
        ours, theirs = (load_checkpoint(run / "frames_0000000800.pt") for run in runs)
        assert torch.equal(ours["torch_rng"], theirs["torch_rng"]) and ours["iteration"] == 2


def test_train_seeds_writes_each_seeds_run_as_its_own_command_would(tmp_path, monkeypatch, capsys) -> None:
    """``marl-vlcm train seeds=[1,2]``: one folder per seed, each with the config, overrides, code record,
    summary and checkpoint of ``train seed=<it>``; a repeated seed, one folder for several seeds and batches
    too large for memory are refused before anything is written."""
    from omegaconf import OmegaConf

    from marl_vlcm import cli
    from marl_vlcm.checkpoint import load_checkpoint

    from conftest import TINY_TRAIN, fails

    monkeypatch.chdir(tmp_path)
    args = [*TINY_TRAIN, "algorithm.entropy_coef=0", "run_dir=runs/s${seed}"]
    cli.main(["train", "seeds=[1,2]", *args])
    for seed in (1, 2):
        run = tmp_path / "runs" / f"s{seed}"
        config = OmegaConf.load(run / "config.yaml")
        assert (config.seed, config.seeds) == (seed, None)
        overrides = yaml.safe_load((run / "overrides.yaml").read_text())  # as given: ${seed} is not resolved
        assert overrides[-1] == f"seed={seed}" and "seeds=[1,2]" not in overrides
        assert "run_dir=runs/s${seed}" in overrides
        assert (run / "code.json").is_file() and (run / "summary.json").is_file()
        assert load_checkpoint(run / "checkpoint.pt")["config"]["seed"] == seed
    # stopped after one iteration and resumed: every seed's run is the one trained through
    half = [a for a in args if not a.startswith("total_frames=")]
    cli.main(["train", "seeds=[1,2]", *half, "total_frames=80", "run_dir=runs/r${seed}"])
    cli.main(["train", "seeds=[1,2]", *half, "total_frames=160", "run_dir=runs/r${seed}", "resume=true"])
    for seed in (1, 2):
        through, resumed = (load_checkpoint(tmp_path / "runs" / f"{p}{seed}" / "checkpoint.pt") for p in "sr")
        assert torch.equal(resumed["torch_rng"], through["torch_rng"]) and resumed["history"][-1]["frames"] == 160
        for name, tensor in through["learner"].items():
            assert torch.equal(resumed["learner"][name], tensor), name
        for i, state in through["optimizer"]["state"].items():
            assert all(torch.equal(resumed["optimizer"]["state"][i][k], v) for k, v in state.items())
    from marl_vlcm.jobs import train

    monkeypatch.setattr(train, "available_memory", lambda: 2**20)  # 1 MiB free: K seeds' batches do not fit
    fails(["train", *args, "seeds=[3,4]"], capsys, r"needs about .* GiB for its batches, more than 80% of the 0.0 GiB")
    monkeypatch.undo()
    monkeypatch.chdir(tmp_path)
    for bad, pattern in ((["seeds=[]"], r"seeds=\[\] is invalid"), (["seeds=[1,1]"], "repeats a seed"),
                         (["seeds=[3,4]", "run_dir=runs/one"], "one folder")):
        fails(["train", *args, *bad], capsys, pattern)
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == ["r1", "r2", "s1", "s2"]


def test_seeds_that_do_not_stack_train_one_process_each_and_say_why(tmp_path, monkeypatch, capfd) -> None:
    """Settings that one process cannot stack name themselves, and ``train seeds=[...]`` with them trains
    each seed in its own process, as ``train seed=<it>``: the same run, bit for bit."""
    from marl_vlcm import cli
    from marl_vlcm.checkpoint import load_checkpoint
    from marl_vlcm.jobs.train import stacking_obstacle

    from conftest import TINY_TRAIN

    for setting, pattern in (("actor.rnn=true", "actor.rnn=true"), ("collector.workers=2", "collector.workers=1"),
                             ("algorithm.entropy_coef=0.01", "entropy by sampling inside the loss")):
        assert re.search(pattern, stacking_obstacle(train_configs(tmp_path / "x", SEEDS[:2], setting)))
    assert stacking_obstacle(train_configs(tmp_path / "x", SEEDS[:2])) is None
    monkeypatch.chdir(tmp_path)
    args = [*TINY_TRAIN, "algorithm.entropy_coef=0", "actor.rnn=true", "actor.hidden=[8]"]
    cli.main(["train", "seeds=[1,2]", *args, "run_dir=runs/s${seed}"])
    assert "training one process per seed" in capfd.readouterr().out
    cli.main(["train", "seed=2", *args, "run_dir=runs/alone"])
    apart, alone = (load_checkpoint(tmp_path / "runs" / name / "checkpoint.pt") for name in ("s2", "alone"))
    assert torch.equal(apart["torch_rng"], alone["torch_rng"])
    for name, tensor in alone["learner"].items():
        assert torch.equal(apart["learner"][name], tensor), name
    assert (tmp_path / "runs" / "s1" / "code.json").is_file()


def test_a_seed_whose_values_go_non_finite_stops_and_the_others_go_on(tmp_path) -> None:
    """A seed whose actor is broken (its weights NaN) stops at its first update with the error its run alone
    gives, writing nothing more; the other seeds finish, each as its run alone."""
    from marl_vlcm.jobs.train import StackedTrainer, Trainer

    stacked = StackedTrainer(train_configs(tmp_path / "together", SEEDS))
    with torch.no_grad():
        for value in stacked.learner.actor_parameters().values(True, True):
            value[1].fill_(float("nan"))
    summaries = stacked.train()
    assert list(stacked.failed) == [SEEDS[1]] and "non-finite values at iteration 1" in stacked.failed[SEEDS[1]]
    assert not (tmp_path / "together" / f"seed{SEEDS[1]}" / "summary.json").exists()
    assert [s["seed"] for s in summaries] == [SEEDS[0], SEEDS[2]]
    for summary in summaries:
        alone = Trainer(train_configs(tmp_path / "alone", [summary["seed"]])[0]).train()
        assert summary["curve"][0]["train/loss_critic"] == pytest.approx(alone["curve"][0]["train/loss_critic"],
                                                                         rel=1e-5)
        assert len(summary["curve"]) == 2


@pytest.mark.parametrize("critic", ["observations", "pretrained-full", "pretrained-head", "pretrained-frozen"])
def test_every_mlp_critic_stacks(tmp_path, mlp_checkpoint, critic: str) -> None:
    """The observation MLP and a pretrained MLP in every mode: each seed's first iteration is its run's alone."""
    from marl_vlcm.jobs.train import StackedTrainer, Trainer

    settings = (["critic.inputs=observations"] if critic == "observations" else
                [f"critic.checkpoint={mlp_checkpoint}", f"critic.mode={critic.split('-')[1]}", "critic.hidden=[16]",
                 "algorithm.value_norm=false",
                 "critic.inputs=observations"])
    seeds = SEEDS[:2]
    settings += ["total_frames=400", "eval.episodes=0"]
    together = StackedTrainer(train_configs(tmp_path / "together", seeds, *settings)).train()
    for k, cfg in enumerate(train_configs(tmp_path / "alone", seeds, *settings)):
        alone = Trainer(cfg).train()
        for key in ("train/loss_objective", "train/loss_critic", "train/actor_grad_norm"):
            assert together[k]["curve"][0][key] == pytest.approx(alone["curve"][0][key], rel=1e-5, abs=1e-7), key


FOUR = [0, 1, 2, 3]
FOUR_ARGS = ["train", "seeds=[0,1,2,3]", "env=offroad-3ag", "env.num_envs=4", "frames_per_batch=120",
             "total_frames=360", "env.max_steps=30", "algorithm.epochs=2", "algorithm.minibatches=2",
             "algorithm.entropy_coef=0", "actor.hidden=[16]", "critic.hidden=[16]", "logger.wandb=false",
             "eval.episodes=4", "checkpoint_every=1"]


@pytest.mark.faults
def test_four_seeds_killed_while_writing_their_checkpoints_resume_exactly(tmp_path, monkeypatch) -> None:
    """``train seeds=[0,1,2,3]`` killed halfway through writing the third seed's checkpoint of iteration 2 (seeds
    0 and 1 have written theirs, seeds 2 and 3 have those of iteration 1), resumed: seeds 0 and 1 go back to
    the checkpoints they kept, and every seed's parameters, optimizer state and random stream are those of the
    four seeds trained through, bit for bit."""
    from marl_vlcm.checkpoint import load_checkpoint

    from conftest import driver

    through = driver("none", "0", *FOUR_ARGS, f"run_dir={tmp_path}/through/seed${{seed}}")
    assert through.returncode == 0, through.stderr[-2000:]
    monkeypatch.setenv("KILL_WRITES_OF", "checkpoint.pt")  # the 7th: seed 2's of iteration 2
    killed = driver("mid", "7", *FOUR_ARGS, f"run_dir={tmp_path}/killed/seed${{seed}}")
    monkeypatch.delenv("KILL_WRITES_OF")
    assert killed.returncode == -signal.SIGKILL
    at = [load_checkpoint(tmp_path / "killed" / f"seed{s}" / "checkpoint.pt")["iteration"] for s in FOUR]
    assert at == [2, 2, 1, 1] and (tmp_path / "killed" / "seed0" / "checkpoint.prev.pt").is_file()
    resumed = driver("none", "0", *FOUR_ARGS, f"run_dir={tmp_path}/killed/seed${{seed}}", "resume=true")
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    for seed in FOUR:
        ours, theirs = (load_checkpoint(tmp_path / side / f"seed{seed}" / "checkpoint.pt")
                        for side in ("killed", "through"))
        assert ours["iteration"] == theirs["iteration"] == 3
        assert not (tmp_path / "killed" / f"seed{seed}" / "checkpoint.prev.pt").exists()
        assert torch.equal(ours["torch_rng"], theirs["torch_rng"])
        for name, tensor in theirs["learner"].items():
            assert torch.equal(ours["learner"][name], tensor), (seed, name)
        for i, state in theirs["optimizer"]["state"].items():
            assert all(torch.equal(ours["optimizer"]["state"][i][k], v) for k, v in state.items())
        summaries = [json.loads((tmp_path / side / f"seed{seed}" / "summary.json").read_text())
                     for side in ("killed", "through")]
        assert summaries[0]["final_eval_return"] == summaries[1]["final_eval_return"]


def test_four_seeds_together_end_inside_the_spread_of_four_runs_alone(tmp_path) -> None:
    """A sanity check, not a statistical test: the final evaluations of four seeds trained together lie inside
    the spread of the same four seeds trained one process each, and each is its own run's to 1e-3."""
    from marl_vlcm import cli

    cli.main([*FOUR_ARGS, f"run_dir={tmp_path}/together/seed${{seed}}"])
    alone = []
    for seed in FOUR:
        cli.main([a for a in FOUR_ARGS if not a.startswith("seeds=")] + [f"seed={seed}",
                                                                        f"run_dir={tmp_path}/alone/seed{seed}"])
        alone.append(json.loads((tmp_path / "alone" / f"seed{seed}" / "summary.json").read_text()))
    together = [json.loads((tmp_path / "together" / f"seed{s}" / "summary.json").read_text()) for s in FOUR]
    low, high = min(s["final_eval_return"] for s in alone), max(s["final_eval_return"] for s in alone)
    for mine, own in zip(together, alone):
        assert low - 1e-3 <= mine["final_eval_return"] <= high + 1e-3
        assert mine["final_eval_return"] == pytest.approx(own["final_eval_return"], rel=1e-3, abs=1e-3)


def test_seeds_at_different_iterations_without_earlier_checkpoints_catch_up(tmp_path) -> None:
    """Seeds that resume from different iterations with no earlier checkpoint to go back to (seed 1 set back
    to its checkpoint of iteration 1): the one behind trains alone until it reaches the other, then both go
    on together; each ends as the seeds trained through, to the floating-point order of the stacked sums."""
    import shutil

    from marl_vlcm import cli
    from marl_vlcm.checkpoint import load_checkpoint

    two = [a.replace("seeds=[0,1,2,3]", "seeds=[0,1]") for a in FOUR_ARGS] + ["keep_checkpoints=true"]
    for side in ("through", "behind"):
        budget = ["total_frames=240"] if side == "behind" else []
        cli.main([*two, f"run_dir={tmp_path}/{side}/seed${{seed}}", *budget])
    behind = tmp_path / "behind" / "seed1"
    shutil.copy(behind / "checkpoints" / "frames_0000000120.pt", behind / "checkpoint.pt")
    cli.main([*two, f"run_dir={tmp_path}/behind/seed${{seed}}", "resume=true"])
    for seed in (0, 1):
        ours, theirs = (load_checkpoint(tmp_path / side / f"seed{seed}" / "checkpoint.pt")
                        for side in ("behind", "through"))
        assert ours["iteration"] == theirs["iteration"] == 3
        for name, tensor in theirs["learner"].items():
            torch.testing.assert_close(ours["learner"][name], tensor, rtol=1e-5, atol=1e-6, msg=name)
