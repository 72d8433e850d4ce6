"""The precision decision: ``auto`` picks bf16 only where it is native, ``bf16`` warns where it is emulated."""

from __future__ import annotations

import logging

import pytest
import torch

from marl_vlcm import precision


@pytest.fixture
def cpu(simulated_cpu):
    """The shared ``simulated_cpu`` fixture (``tests/conftest.py``) under a short name."""
    return simulated_cpu


def test_avx2_cpu_auto_is_fp32_without_probe(cpu, caplog) -> None:
    probes = cpu("AVX2")
    with caplog.at_level(logging.WARNING):
        assert precision.resolve_precision("auto", "cpu") == "fp32"
    assert probes == [] and not caplog.records  # the kernels settle it: no probe, no warning


def test_emulated_bf16_runs_bf16_with_one_warning_naming_the_ratio(cpu, caplog) -> None:
    cpu("AVX2", ratio=8.7)
    with caplog.at_level(logging.WARNING):
        assert precision.resolve_precision("bf16", "cpu") == "bf16"
        assert precision.resolve_precision("bf16", "cpu") == "bf16"
    assert len(caplog.records) == 1
    message = caplog.records[0].getMessage()
    assert "8.7x" in message and "precision=auto" in message and "AVX2" in message


@pytest.mark.parametrize(("flags", "name"), [((True, False), "AVX512-BF16"), ((False, True), "AMX")])
def test_native_cpu_auto_is_bf16_silently(cpu, caplog, flags, name) -> None:
    probes = cpu("AVX512", *flags)
    with caplog.at_level(logging.WARNING):
        assert precision.resolve_precision("auto", "cpu") == "bf16"
        assert precision.resolve_precision("bf16", "cpu") == "bf16"
    assert probes == [] and not caplog.records
    assert name in precision.cpu_bf16_support().reason


@pytest.mark.parametrize(("ratio", "expected"), [(0.6, "bf16"), (3.0, "fp32")])
def test_inconclusive_capability_is_decided_by_the_probe(cpu, ratio, expected) -> None:
    probes = cpu("AVX512", ratio=ratio)  # AVX-512 without BF16/AMX flags reported
    assert precision.resolve_precision("auto", "cpu") == expected
    assert probes == [ratio]


def test_fp32_never_probes_and_bad_names_list_the_choices(cpu) -> None:
    probes = cpu("AVX2")
    assert precision.resolve_precision("fp32", "cpu") == "fp32" and probes == []
    with pytest.raises(ValueError, match=r"precision='fp16' is invalid; valid: auto, fp32, bf16"):
        precision.resolve_precision("fp16", "cpu")


def test_probe_returns_a_positive_ratio() -> None:
    assert precision.probe_bf16_ratio(seconds=0.05, size=32) > 0


@pytest.mark.parametrize(("native", "expected"), [(False, "fp32"), (True, "bf16")])
def test_train_auto_runs_and_records_the_resolved_precision(cpu, tmp_path, native, expected) -> None:
    from marl_vlcm import cli
    from marl_vlcm.checkpoint import load_checkpoint

    cpu("AVX512", avx512_bf16=native, ratio=9.0)
    run_dir = tmp_path / "run"
    cli.main(["train", "env=rware-tiny-2ag", "critic=mlp", f"run_dir={run_dir}", "precision=auto", "total_frames=80",
              "frames_per_batch=40", "env.num_envs=2", "env.max_steps=10", "algorithm.epochs=1",
              "algorithm.minibatches=1", "actor.hidden=[8]", "critic.hidden=[8]", "eval.episodes=0",
              "logger.wandb=false"])
    state = load_checkpoint(run_dir / "checkpoint.pt")
    assert state["config"]["precision"] == "auto" and state["precision"] == expected


def test_every_default_is_fp32_whatever_the_cpu(bf16_native_cpu, capsys) -> None:
    """On a bf16-native CPU the defaults stay fp32: ``auto`` and ``bf16`` are opt-ins."""
    from marl_vlcm import cli
    from marl_vlcm.jobs.train_config import TrainConfig

    assert precision.resolve_precision("auto", "cpu") == "bf16"  # the simulated CPU is bf16-native
    assert TrainConfig.precision == "fp32"
    for preset in ("offroad", "rware", "benchmarl"):
        cli.main(["train", f"preset={preset}", "--cfg", "job"])
        assert "\nprecision: fp32\n" in capsys.readouterr().out, preset
    for critic in ("mlp", "vlcm"):
        cli.main(["train", f"critic={critic}", "--cfg", "job"])
        assert "\nprecision: fp32\n" in capsys.readouterr().out, critic


def test_train_on_a_bf16_native_cpu_runs_fp32_by_default(bf16_native_cpu, tmp_path) -> None:
    from marl_vlcm import cli
    from marl_vlcm.checkpoint import load_checkpoint

    run_dir = tmp_path / "run"
    cli.main(["train", "env=rware-tiny-2ag", "critic=mlp", f"run_dir={run_dir}", "total_frames=40",
              "frames_per_batch=40", "env.num_envs=2", "env.max_steps=10", "algorithm.epochs=1",
              "algorithm.minibatches=1", "actor.hidden=[8]", "critic.hidden=[8]", "eval.episodes=0",
              "logger.wandb=false"])
    assert load_checkpoint(run_dir / "checkpoint.pt")["precision"] == "fp32"


TINY = ["critic=mlp", "seed=0", "total_frames=160", "frames_per_batch=80", "env.num_envs=4", "env.max_steps=10",
        "algorithm.epochs=1", "algorithm.minibatches=2", "actor.hidden=[16]", "critic.hidden=[16]",
        "eval.episodes=2", "eval.video=false", "logger.wandb=false"]  # as tests/reference_results.py
# bf16 train checkpoints in the wrapped layout (``critic.critic.*``, the actor's network under ``module.``),
# written by marl-vlcm 0.1.0 with TINY on env=offroad-3ag, and on env=offroad-2ag with a GRU actor
WRAPPED = {"offroad-3ag": ("wrapped-bf16-offroad-3ag.pt", []),
           "offroad-2ag": ("wrapped-bf16-offroad-2ag-rnn.pt", ["actor.rnn=true", "algorithm.chunk_length=5"])}


def _data(name: str):
    from pathlib import Path

    return Path(__file__).resolve().parent / "data" / name


@pytest.mark.parametrize("env", list(WRAPPED))
def test_a_wrapped_layout_bf16_checkpoint_evaluates_and_resumes(env, tmp_path, capsys) -> None:
    import shutil

    from marl_vlcm import cli
    from marl_vlcm.checkpoint import load_checkpoint
    from marl_vlcm.jobs.actors import load_actor

    name, extra = WRAPPED[env]
    state = load_checkpoint(_data(name))
    assert state["precision"] == "bf16" and any(k.startswith("critic.critic.") for k in state["learner"])
    actor, _ = load_actor(str(_data(name)))  # evaluation: fp32, the wrapper segments mapped away
    old = [v for k, v in state["learner"].items() if k.startswith("actor.")]
    assert [torch.equal(a, b) for a, b in zip(actor.state_dict().values(), old)] == [True] * len(old)
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    shutil.copy(_data(name), run_dir / "checkpoint.pt")
    with pytest.raises(SystemExit):  # refused before anything is written
        cli.main(["train", f"env={env}", f"run_dir={run_dir}", *TINY, *extra, "precision=fp32",
                  "total_frames=240", "resume=true"])
    assert "was trained in bf16, but precision=fp32 runs in fp32" in capsys.readouterr().err
    assert sorted(p.name for p in run_dir.iterdir()) == ["checkpoint.pt"]
    cli.main(["train", f"env={env}", f"run_dir={run_dir}", *TINY, *extra, "precision=bf16", "total_frames=240",
              "resume=true"])
    resumed = load_checkpoint(run_dir / "checkpoint.pt")
    assert resumed["iteration"] == 3 and not any(k.startswith("critic.critic.") for k in resumed["learner"])


def test_checkpoints_have_one_layout_and_evaluate_in_fp32(tmp_path) -> None:
    from marl_vlcm import cli
    from marl_vlcm.checkpoint import load_checkpoint
    from marl_vlcm.jobs.actors import load_actor

    keys = {}
    for name in ("fp32", "bf16"):
        run_dir = tmp_path / name
        cli.main(["train", "env=offroad-3ag", f"run_dir={run_dir}", *TINY, f"precision={name}", "total_frames=80",
                  "eval.episodes=0"])
        keys[name] = list(load_checkpoint(run_dir / "checkpoint.pt")["learner"])
        actor, _ = load_actor(str(run_dir / "checkpoint.pt"))
        assert all(p.dtype == torch.float32 for p in actor.parameters())
    assert keys["fp32"] == keys["bf16"]
