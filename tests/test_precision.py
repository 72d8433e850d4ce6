"""The precision decision: ``auto`` picks bf16 only where it is native, ``bf16`` warns where it is emulated."""

from __future__ import annotations

import logging

import pytest
import torch

from marl_vlcm import precision


@pytest.fixture
def cpu(monkeypatch):
    """Set what torch reports about the CPU and what the matmul probe measures; count the probes."""
    probes = []

    def configure(capability: str, avx512_bf16: bool = False, amx: bool = False, ratio: float = 9.0):
        monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: capability)
        monkeypatch.setattr(precision, "_cpu_flags", lambda: (avx512_bf16, amx))
        monkeypatch.setattr(precision, "probe_bf16_ratio", lambda *a, **k: probes.append(ratio) or ratio)
        precision.cpu_bf16_support.cache_clear()
        precision._warn_emulated.cache_clear()
        return probes

    yield configure
    precision.cpu_bf16_support.cache_clear()
    precision._warn_emulated.cache_clear()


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
    cli.main(["train", "env=rware-tiny-2ag", "critic=mlp", f"run_dir={run_dir}", "total_frames=80",
              "frames_per_batch=40", "env.num_envs=2", "env.max_steps=10", "algorithm.epochs=1",
              "algorithm.minibatches=1", "actor.hidden=[8]", "critic.hidden=[8]", "eval.episodes=0",
              "logger.wandb=false"])
    state = load_checkpoint(run_dir / "checkpoint.pt")
    assert state["config"]["precision"] == "auto" and state["precision"] == expected
