"""Fixed seeds keep giving the same figures: tiny MAPPO runs on both worlds, a tiny collection and a tiny
MA-VLCM pretraining, against ``tests/data/reference_results.json`` (written by
``python tools/reference_results.py tests/data/reference_results.json``; rewrite it only for a change that is
meant to change results, and say so in the commit)."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("reference_results", ROOT / "tools" / "reference_results.py")
reference_results = importlib.util.module_from_spec(spec)
spec.loader.exec_module(reference_results)


def differences(expected, got, path: str = "") -> list[str]:
    """Where ``got`` differs from ``expected`` (numbers to a relative 1e-5), as readable paths."""
    if isinstance(expected, dict) and isinstance(got, dict):
        keys = sorted(set(expected) | set(got))
        return [d for k in keys for d in differences(expected.get(k), got.get(k), f"{path}/{k}")]
    if isinstance(expected, list) and isinstance(got, list) and len(expected) == len(got):
        return [d for i, (a, b) in enumerate(zip(expected, got)) for d in differences(a, b, f"{path}[{i}]")]
    if isinstance(expected, (int, float)) and isinstance(got, (int, float)):
        return [] if math.isclose(expected, got, rel_tol=1e-5, abs_tol=1e-7) else [f"{path}: {expected} -> {got}"]
    return [] if expected == got else [f"{path}: {expected!r} -> {got!r}"]


def test_fixed_seeds_give_the_recorded_figures(tmp_path: Path) -> None:
    expected = json.loads((ROOT / "tests" / "data" / "reference_results.json").read_text())
    got = json.loads(json.dumps(reference_results.measure(tmp_path)))
    assert not differences(expected, got), "\n".join(differences(expected, got))
