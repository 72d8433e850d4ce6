"""``marl-vlcm train`` and ``evaluate-policy``: smoke runs per world family, exact resume, bad configs."""

from __future__ import annotations

import importlib.util
import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import time
import zlib
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from marl_vlcm import cli
from marl_vlcm.checkpoint import config_differences, default_values
from marl_vlcm.critics.mlp.config import MlpCriticConfig
from marl_vlcm.jobs.train import Trainer, validate
from marl_vlcm.jobs.train_config import EnvConfig, LoggerConfig, TrainConfig

from conftest import (
    COLLECT,
    LEVELS,
    PRETRAIN,
    ROOT,
    TINY_TRAIN,
    TRAIN,
    assert_equal_tensors,
    critic_tensors,
    driver,
    fails,
    learner,
    shard_digests,
    tree,
)

TINY = TINY_TRAIN


NEEDS_VMAS = pytest.mark.skipif(importlib.util.find_spec("vmas") is None, reason="the vmas extra is not installed")


@pytest.mark.parametrize(("env", "precision"), [("rware-tiny-2ag", "fp32"), ("offroad-3ag", "fp32"),
                                               ("offroad-3ag-discrete", "bf16"),
                                               pytest.param("vmas/balance", "bf16", marks=NEEDS_VMAS),
                                               pytest.param("vmas/navigation", "fp32", marks=NEEDS_VMAS)])
def test_train_two_iterations(env: str, precision: str, tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    cli.main(["train", f"env={env}", "critic=mlp", "seed=0", f"run_dir={run_dir}", f"precision={precision}", *TINY])
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["frames"] == 160 and len(summary["curve"]) == 2
    for key in ("train/loss_critic", "train/explained_variance", "train/entropy", "time/fps"):
        assert key in summary["curve"][-1]
    assert "eval/team_return" in summary["curve"][-1]
    for name in ("checkpoint.pt", "curve.png", "config.yaml", "csv/scalars/time/fps.csv"):
        assert (run_dir / name).exists(), name
    if not env.startswith("vmas"):
        assert (run_dir / "eval.gif").exists()
    out = tmp_path / "evaluation"
    cli.main(["evaluate-policy", f"checkpoint={run_dir / 'checkpoint.pt'}", "episodes=2", f"run_dir={out}"])
    assert "eval/team_return" in json.loads((out / "evaluation.json").read_text())


def test_multirun_sweep_and_its_plot(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    root = tmp_path / "sweep"
    cli.main(["train", "-m", "env=offroad-3ag", "seed=0,1", f"run_dir={root}/seed${{seed}}", *TINY,
              "eval.video=false"])
    assert sorted(p.name for p in root.iterdir()) == ["seed0", "seed1"]
    cli.main(["plot-sweep", f"root={root}"])
    assert (root / "sweep.png").stat().st_size > 0


@pytest.mark.e2e
def test_multiprocess_collection(tmp_path: Path) -> None:
    run_dir = tmp_path / "workers"
    cli.main(["train", "env=offroad-3ag", "collector.workers=2", f"run_dir={run_dir}", *TINY, "eval.episodes=0"])
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["frames"] == 160 and "train/team_return" in summary["curve"][-1]


def tiny_config(run_dir: Path, **overrides) -> TrainConfig:
    cfg = OmegaConf.structured(TrainConfig(env=EnvConfig(name="offroad-3ag", num_envs=4, max_steps=10),
                                           critic=MlpCriticConfig(hidden=[16]), run_dir=str(run_dir),
                                           total_frames=240, frames_per_batch=80, logger=LoggerConfig(wandb=False),
                                           checkpoint_every=1))
    cfg.actor.hidden, cfg.algorithm.minibatches, cfg.algorithm.epochs = [16], 2, 2
    return OmegaConf.to_object(OmegaConf.merge(cfg, overrides))


def test_recurrent_actor_trains_records_and_evaluates(tmp_path: Path) -> None:
    """A GRU actor on a world whose episodes (10 steps) end inside a rollout row (20 steps, chunks of 5)."""
    run_dir = tmp_path / "rnn"
    cli.main(["train", "env=offroad-3ag", f"run_dir={run_dir}", "actor.rnn=true", "algorithm.chunk_length=5",
              *TINY])
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["frames"] == 160 and "eval/team_return" in summary["curve"][-1]
    assert (run_dir / "eval.gif").exists()
    out = tmp_path / "evaluation"
    cli.main(["evaluate-policy", f"checkpoint={run_dir / 'checkpoint.pt'}", "episodes=2", f"run_dir={out}",
              "deterministic=false"])  # sampled actions
    assert "eval/team_return" in json.loads((out / "evaluation.json").read_text())


@pytest.mark.parametrize(("rnn", "precision"), [(False, "fp32"), (True, "fp32"), (False, "bf16")])
def test_resume_ends_with_the_same_parameters(tmp_path: Path, rnn: bool, precision: str) -> None:
    actor = {"actor": {"rnn": rnn}, "algorithm": {"chunk_length": 5}, "precision": precision}
    uninterrupted = Trainer(tiny_config(tmp_path / "a", **actor))
    uninterrupted.train()
    killed = Trainer(tiny_config(tmp_path / "b", **actor))
    metrics = killed._iteration()  # one iteration, its checkpoint, then the process "dies"...
    killed.history.append(metrics)
    killed.logger.log(metrics, step=metrics["frames"])
    killed._save()
    killed.logger.log(metrics, step=2 * metrics["frames"])  # ...after logging an iteration it did not save
    killed.collector.shutdown()
    resumed = Trainer(tiny_config(tmp_path / "b", resume=True, **actor))
    assert resumed.iteration == 1
    resumed.train()
    a, b = uninterrupted.learner.state_dict(), resumed.learner.state_dict()
    assert a.keys() == b.keys()
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, msg=key)
    def logged_steps(run: str) -> list[int]:
        return [int(row.split(",")[0]) for row in (tmp_path / run / "csv/scalars/time/fps.csv").read_text().split()]

    assert logged_steps("a") == logged_steps("b") == [80, 160, 240]  # no step lost or repeated by the resume
    # a run replacing another (overwrite=true) starts its CSVs empty
    Trainer(tiny_config(tmp_path / "a", overwrite=True, **actor)).train()
    assert logged_steps("a") == [80, 160, 240]


@pytest.mark.parametrize(("overrides", "message"), [
    ({"env": {"name": "rware-huge"}}, "env='rware-huge' is invalid; valid envs:"),
    ({"critic": {"name": "vlm"}}, "critic='vlm' is invalid; valid critics: mlp"),
    ({"total_frames": -5}, "total_frames=-5 is invalid"),
    ({"frames_per_batch": 81}, "frames_per_batch=81 is invalid: it must be a multiple of env.num_envs * "
                               "collector.workers = 4 (nothing is cut or rounded); nearest valid: 80 or 84"),
    ({"frames_per_batch": 84, "algorithm": {"minibatches": 8}},
     "a multiple of algorithm.minibatches = 8 (nothing is cut or rounded); nearest valid: 80 or 88"),
    ({"total_frames": 51_200, "frames_per_batch": 19_200},
     "total_frames=51200 is invalid: it must be a multiple of frames_per_batch = 19200 (nothing is cut or "
     "rounded); nearest valid: 38400 or 57600"),
    ({"eval": {"every_frames": 100}}, "eval.every_frames=100 is invalid: it must be a multiple of frames_per_batch "
                                      "= 80 (nothing is cut or rounded); nearest valid: 80 or 160"),
    ({"env": {"overrides": {"max_steps": 20}}},
     "env.max_steps=10 and env.overrides.max_steps=20 disagree; valid: set the episode limit once, as env.max_steps"),
    ({"actor": {"rnn": True, "share_params": False}}, "actor.rnn=true needs actor.share_params=true"),
    ({"actor": {"rnn": True}, "algorithm": {"chunk_length": 7}},
     "algorithm.chunk_length=7 is invalid with actor.rnn=true: it must divide the 20 steps per env"),
    ({"actor": {"rnn": True}, "algorithm": {"chunk_length": 20, "minibatches": 8}},
     "algorithm.minibatches=8 is invalid with actor.rnn=true: a batch has only 4 chunks"),
])
def test_invalid_config_fails_before_work(tmp_path: Path, overrides: dict, message: str) -> None:
    cfg = tiny_config(tmp_path / "bad")
    merged = OmegaConf.merge(OmegaConf.structured(cfg), overrides)
    with pytest.raises(ValueError, match=re.escape(message)):
        validate(OmegaConf.to_object(merged))
    assert not (tmp_path / "bad").exists()


def test_cli_rejects_unknown_env_group(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(SystemExit):
        cli.main(["train", "env=nope", f"run_dir={tmp_path}", *TINY])
    err = capsys.readouterr().err
    assert "env/nope" in err and "offroad-3ag" in err


def test_wandb_logs_offline_by_default(tmp_path: Path) -> None:
    run_dir = tmp_path / "wandb_run"
    cli.main(["train", "env=offroad-3ag", f"run_dir={run_dir}", *[o for o in TINY if not o.startswith("logger.")],
              "eval.episodes=0"])
    runs = list((run_dir / "wandb").glob("offline-run-*/run-*.wandb"))
    assert len(runs) == 1 and runs[0].stat().st_size > 0


def test_resume_accepts_a_field_added_since_at_its_default_only(tmp_path: Path) -> None:
    """A checkpoint saved before a config field existed resumes while that field keeps its default (the
    behaviour the run was trained with); a non-default value of the new field is a difference."""
    cfg = tiny_config(tmp_path / "run")
    saved = asdict(cfg)
    del saved["algorithm"]["clip_epsilon"]  # as if the field had been added after the run was saved
    assert config_differences(saved, asdict(cfg), (), default_values(cfg)) == []
    cfg.algorithm.clip_epsilon = 0.3
    assert config_differences(saved, asdict(cfg), (), default_values(cfg)) == [
        "algorithm.clip_epsilon: '<absent>' -> 0.3"]
    assert config_differences(saved, asdict(cfg), ()) != []  # without defaults, every absent field differs


def test_summary_is_strict_json_and_states_the_frames_run(tmp_path: Path) -> None:
    """No evaluation (``eval.episodes=0``) and no episode ended: the final returns are null, not NaN."""
    run_dir = tmp_path / "run"
    cli.main(["train", "env=offroad-3ag", f"run_dir={run_dir}", *TINY, "eval.episodes=0", "env.max_steps=100"])
    text = (run_dir / "summary.json").read_text()
    summary = json.loads(text, parse_constant=lambda name: pytest.fail(f"summary.json holds {name}"))
    assert summary["final_eval_return"] is None and summary["final_team_return"] is None
    assert (summary["frames"], summary["iterations"], summary["frames_per_batch"]) == (160, 2, 80)


def kill_at_random_time(command: list[str], seed: int, low: float, high: float) -> None:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    process = subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(random.Random(seed).uniform(low, high))
    process.send_signal(signal.SIGKILL)
    process.wait()


@pytest.mark.faults
def test_mappo_divergence_stops_before_a_bad_checkpoint(trained: Path, tmp_path: Path,
                                                        capsys: pytest.CaptureFixture) -> None:
    """The issue's ``actor.lr=critic.lr=1e30``: stopped at the iteration that diverged, naming it and the
    quantities; no non-finite checkpoint is written, and ``evaluate-policy`` refuses one."""
    from marl_vlcm.checkpoint import non_finite_tensors

    run_dir = tmp_path / "diverged"
    fails([*TRAIN, f"run_dir={run_dir}", "actor.lr=1e30", "critic.lr=1e30"], capsys,
          r"FloatingPointError: non-finite values at iteration 1: loss loss_objective=nan.*"
          r"non-finite learner tensor.*no checkpoint was written")
    assert not (run_dir / "checkpoint.pt").exists() and not (run_dir / "summary.json").exists()
    state = torch.load(trained / "checkpoint.pt", weights_only=True)
    assert not non_finite_tensors(state["learner"])
    state["learner"][next(k for k in state["learner"] if k.startswith("actor."))].fill_(float("nan"))
    torch.save(state, tmp_path / "poisoned.pt")
    fails(["evaluate-policy", f"checkpoint={tmp_path / 'poisoned.pt'}", "episodes=1", f"run_dir={tmp_path / 'eval'}",
           "video=false"], capsys, r"poisoned\.pt holds 1 non-finite tensor")


@pytest.mark.faults
@pytest.mark.slow
@pytest.mark.parametrize("mode", ["mid", "after"])
@pytest.mark.parametrize("n", [2, 3, 4])  # config.yaml, then checkpoint.pt after iterations 1, 2, 3
def test_train_killed_at_a_checkpoint_write_resumes_to_equal_parameters(train_reference: Path, tmp_path: Path,
                                                                         mode: str, n: int) -> None:
    run_dir = tmp_path / "killed"
    driver(mode, str(n), *TRAIN, f"run_dir={run_dir}")
    resume = f"resume={str((run_dir / 'checkpoint.pt').exists()).lower()}"
    final = driver("none", "0", *TRAIN, f"run_dir={run_dir}", resume)
    assert final.returncode == 0, final.stderr[-2000:]
    assert_equal_tensors(learner(run_dir), learner(train_reference))


@pytest.mark.faults
@pytest.mark.slow
@pytest.mark.parametrize("seed", range(2))
@pytest.mark.parametrize("job", ["train", "pretrain", "collect"])
def test_killed_at_a_random_time_resumes_to_equal_results(dataset: Path, train_reference: Path,
                                                          pretrain_reference: Path, tmp_path: Path, job: str,
                                                          seed: int) -> None:
    run_dir = tmp_path / "killed"
    args = {"train": [*TRAIN, f"run_dir={run_dir}"],
            "pretrain": [*PRETRAIN, f"data.train=[{dataset}]", f"run_dir={run_dir}"],
            "collect": [*COLLECT, f"out_dir={run_dir}", "pilot_episodes=2", *LEVELS]}[job]
    kill_at_random_time([sys.executable, "-m", "marl_vlcm.cli", *args], seed=zlib.crc32(f"{job}/{seed}".encode()),
                        low=3.0, high=12.0)
    state = {"train": "checkpoint.pt", "pretrain": "trainer_state.pt", "collect": None}[job]
    resume = [f"resume={str((run_dir / state).exists()).lower()}"] if state else []
    final = driver("none", "0", *args, *resume)
    assert final.returncode == 0, final.stderr[-2000:]
    if job == "train":
        assert_equal_tensors(learner(run_dir), learner(train_reference))
    elif job == "pretrain":
        assert_equal_tensors(critic_tensors(run_dir), critic_tensors(pretrain_reference))
    else:
        assert shard_digests(run_dir) == shard_digests(dataset)


@pytest.mark.faults
@pytest.mark.slow
@pytest.mark.parametrize("lr", ["actor.lr=1e30", "critic.lr=1e30"])
def test_mappo_divergence_of_one_network_is_stopped(tmp_path: Path, capsys: pytest.CaptureFixture, lr: str) -> None:
    from marl_vlcm.checkpoint import non_finite_tensors

    run_dir = tmp_path / "diverged"
    capsys.readouterr()
    try:
        cli.main([*TRAIN, f"run_dir={run_dir}", lr, "total_frames=800"])
    except SystemExit as exit:
        assert exit.code != 0 and re.search(r"non-finite values at iteration \d+", capsys.readouterr().err)
    if (run_dir / "checkpoint.pt").exists():  # whatever was saved is finite, and so is what it reports
        assert not non_finite_tensors(learner(run_dir))
    if (run_dir / "summary.json").exists():
        summary = json.loads((run_dir / "summary.json").read_text())
        assert all(np.isfinite(v) for h in summary["curve"] for k, v in h.items() if k.startswith("train/loss"))


@pytest.mark.faults
def test_a_finished_train_run_is_not_overwritten(trained: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    run_dir = Path(shutil.copytree(trained, tmp_path / "finished"))
    before = tree(run_dir)
    fails([*TRAIN, f"run_dir={run_dir}", "seed=5", "total_frames=80"], capsys,
          r"holds a finished `marl-vlcm train` run \(summary.json, checkpoint.pt\); "
          r"rerun with resume=true.*overwrite=true")
    fails([*TRAIN, f"run_dir={run_dir}", "total_frames=80", "resume=true", "overwrite=true"], capsys,
          "resume=true and overwrite=true contradict each other")
    assert tree(run_dir) == before
    (run_dir / "summary.json").unlink()  # killed after a checkpoint: unfinished, still not replaced silently
    fails([*TRAIN, f"run_dir={run_dir}", "seed=5", "total_frames=80"], capsys,
          r"holds an unfinished `marl-vlcm train` run \(checkpoint.pt, no summary.json\)")
    (run_dir / "checkpoints").mkdir()
    (run_dir / "checkpoints" / "frames_0000000999.pt").write_bytes(b"old run")
    cli.main([*TRAIN, f"run_dir={run_dir}", "seed=5", "total_frames=80", "overwrite=true"])
    summary = json.loads((run_dir / "summary.json").read_text())
    assert (summary["seed"], summary["frames"]) == (5, 80)
    assert not (run_dir / "checkpoints").exists()  # nothing of the old run passes for the new one's
    assert torch.load(run_dir / "checkpoint.pt", weights_only=True)["config"]["seed"] == 5


@pytest.mark.faults
@pytest.mark.parametrize("args, pattern", [
    (["seed=-1"], r"seed=-1 is invalid: expected an int >= 0"),
    (["env.max_steps=0"], r"env.max_steps=0 is invalid: expected a positive int"),
    (["checkpoint_every=0"], r"checkpoint_every=0 is invalid: expected a positive int"),
    (["algorithm.gamma=2"], r"algorithm.gamma=2.0 is invalid: expected a number in \(0, 1\]"),
    (["actor.lr=-1"], r"actor.lr=-1.0 is invalid: expected a positive learning rate"),
    (["critic.lr=0"], r"critic.lr=0.0 is invalid: expected a positive learning rate"),
    (["critic.checkpoint=VLCM"], r"critic.checkpoint=.* is an MA-VLCM checkpoint \(marl-vlcm pretrain\), not a "
                                 r"pretrain-mlp one: use critic=vlcm"),
    (["critic=vlcm", "critic.checkpoint=MLP"],
     r"is a pretrain-mlp checkpoint, not an MA-VLCM one: use it with critic=mlp"),
])
def test_train_checks_every_argument_before_writing(args: list[str], pattern: str, vlcm_checkpoint: Path,
                                                    mlp_checkpoint: Path, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture) -> None:
    args = [a.replace("VLCM", str(vlcm_checkpoint)).replace("MLP", str(mlp_checkpoint)) for a in args]
    run_dir = tmp_path / "run"
    train = [a for a in TRAIN if "critic=vlcm" not in args or not a.startswith("critic.")]  # MLP-only keys
    fails([*train, f"run_dir={run_dir}", *args], capsys, pattern)
    assert not run_dir.exists() or not any(run_dir.iterdir())  # nothing written (Hydra makes the folder)


@pytest.mark.parametrize("preset, world", [("offroad", "offroad-3ag"), ("rware", "rware-tiny-2ag"),
                                           ("benchmarl", "vmas/balance")])
def test_every_train_preset_is_valid_on_its_world(preset: str, world: str) -> None:
    """A shipped preset passes the checks a run makes before any work (its budgets divide evenly, ...)."""
    from marl_vlcm import configs
    from marl_vlcm.jobs.train import validate

    node, _ = configs.compose("train", [f"env={world}", f"preset={preset}"])
    validate(configs.merged(node, {}))
