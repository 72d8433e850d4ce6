"""Fixed seeds keep giving the same figures: tiny MAPPO runs on both worlds, a tiny collection and a tiny
MA-VLCM pretraining in fp32, against ``tests/data/reference_results.json`` (written by
``python tests/reference_results.py tests/data/reference_results.json``), and the MAPPO runs in bf16 against
``tests/data/reference_results_bf16.json`` (``... reference_results_bf16.json --bf16``). Rewrite them only for a
change that is meant to change results, and say so in the commit.

fp32 figures agree to 1e-5 on every CPU. bf16 ones agree to 1e-3: bf16 matmuls round in another order where
the CPU runs them natively (AVX512-BF16) than where torch emulates them (AVX2), which moves the losses by
up to ~1e-4 relative over these two iterations."""

from __future__ import annotations

import json
import math
from pathlib import Path

import reference_results

ROOT = Path(__file__).resolve().parents[1]


def differences(expected, got, path: str = "", rel: float = 1e-5, abs_: float = 1e-7) -> list[str]:
    """Where ``got`` differs from ``expected`` (numbers to a relative ``rel``), as readable paths."""
    if isinstance(expected, dict) and isinstance(got, dict):
        keys = sorted(set(expected) | set(got))
        return [d for k in keys for d in differences(expected.get(k), got.get(k), f"{path}/{k}", rel, abs_)]
    if isinstance(expected, list) and isinstance(got, list) and len(expected) == len(got):
        return [d for i, (a, b) in enumerate(zip(expected, got))
                for d in differences(a, b, f"{path}[{i}]", rel, abs_)]
    if isinstance(expected, (int, float)) and isinstance(got, (int, float)):
        return [] if math.isclose(expected, got, rel_tol=rel, abs_tol=abs_) else [f"{path}: {expected} -> {got}"]
    return [] if expected == got else [f"{path}: {expected!r} -> {got!r}"]


def test_fixed_seeds_give_the_recorded_figures(tmp_path: Path) -> None:
    expected = json.loads((ROOT / "tests" / "data" / "reference_results.json").read_text())
    got = json.loads(json.dumps(reference_results.measure(tmp_path)))
    assert not differences(expected, got), "\n".join(differences(expected, got))


def test_fixed_seeds_give_the_recorded_figures_in_bf16(tmp_path: Path) -> None:
    expected = json.loads((ROOT / "tests" / "data" / "reference_results_bf16.json").read_text())
    got = json.loads(json.dumps(reference_results.measure_train(tmp_path, "bf16")))
    found = differences(expected, got, rel=1e-3, abs_=1e-6)
    assert not found, "\n".join(found)
    fp32 = json.loads((ROOT / "tests" / "data" / "reference_results.json").read_text())
    assert differences({k: fp32[k] for k in got}, got), "the bf16 runs gave the fp32 figures: autocast did not run"


def test_one_seed_in_a_seed_list_is_the_run_of_that_seed_bit_for_bit(tmp_path: Path) -> None:
    """``train seeds=[0]`` is the run of ``seed=0`` (one seed trains as today, unstacked): the same curve and
    parameters exactly, not to a tolerance, and the recorded figures."""
    import torch

    from marl_vlcm import cli
    from marl_vlcm.checkpoint import load_checkpoint

    world = reference_results.WORLDS[0]
    cli.main(["train", f"env={world}", "seeds=[0]", f"run_dir={tmp_path}/seed${{seed}}", *reference_results.TRAIN])
    cli.main(["train", f"env={world}", "seed=0", f"run_dir={tmp_path}/alone", *reference_results.TRAIN])
    listed, alone = (json.loads((tmp_path / name / "summary.json").read_text())["curve"] for name in ("seed0", "alone"))
    assert [{k: v for k, v in p.items() if not k.startswith("time/")} for p in listed] == [
        {k: v for k, v in p.items() if not k.startswith("time/")} for p in alone]
    ours, theirs = (load_checkpoint(tmp_path / name / "checkpoint.pt")["learner"] for name in ("seed0", "alone"))
    assert all(torch.equal(ours[name], tensor) for name, tensor in theirs.items())
    expected = json.loads((ROOT / "tests" / "data" / "reference_results.json").read_text())[f"train/{world}"]
    got = [{k: point[k] for k in reference_results.TRAIN_KEYS if k in point} for point in listed]
    assert not differences(expected, got), "\n".join(differences(expected, got))
