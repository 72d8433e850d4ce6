"""Fixtures shared by the test files: the tiny budgets every smoke run uses, and tiny datasets collected once
per test process."""

from __future__ import annotations

import ast
from collections.abc import Callable
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "marl_vlcm"

# a MAPPO run of two iterations on small networks (add env=, critic= and run_dir=)
TINY_TRAIN = ["total_frames=160", "frames_per_batch=80", "env.num_envs=4", "env.max_steps=10", "logger.wandb=false",
              "algorithm.epochs=1", "algorithm.minibatches=2", "actor.hidden=[16]", "critic.hidden=[16]",
              "eval.episodes=2"]
# the two ends of the level spectrum, the cheapest collection that still has returns to rank
TWO_LEVELS = "levels=[{name: random, kind: random}, {name: expert}]"
# with ``tiny_dataset()``: a split of two worlds (``<dir>/offroad-2ag``, ``<dir>/offroad-3ag``) instead of one
TINY_SPLIT = ["max_steps=10", "worlds=[{env: offroad-2ag, overrides: {map_size: 24}}, "
              "{env: offroad-3ag, overrides: {map_size: 24}}]"]


@pytest.fixture
def simulated_cpu(monkeypatch: pytest.MonkeyPatch) -> Callable[..., list[float]]:
    """``simulated_cpu(capability, avx512_bf16=False, amx=False, ratio=9.0)``: make torch report that CPU
    capability and bf16 flags and the bf16 matmul probe measure ``ratio``, so that ``precision=auto``'s
    choice is tested on any machine; returns the list of probe results (one entry per probe run)."""
    import torch

    from marl_vlcm import precision

    probes: list[float] = []

    def configure(capability: str, avx512_bf16: bool = False, amx: bool = False, ratio: float = 9.0) -> list[float]:
        monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: capability)
        monkeypatch.setattr(precision, "_cpu_flags", lambda: (avx512_bf16, amx))
        monkeypatch.setattr(precision, "probe_bf16_ratio", lambda *a, **k: probes.append(ratio) or ratio)
        precision.cpu_bf16_support.cache_clear()
        precision._warn_emulated.cache_clear()
        return probes

    yield configure
    precision.cpu_bf16_support.cache_clear()
    precision._warn_emulated.cache_clear()


@pytest.fixture
def bf16_native_cpu(simulated_cpu) -> None:
    """A CPU with native bf16 (AVX512 with AVX512-BF16, as Zen 4 and Sapphire Rapids), on any machine."""
    simulated_cpu("AVX512", avx512_bf16=True, ratio=0.6)


@pytest.fixture
def tiny_train() -> list[str]:
    """:data:`TINY_TRAIN` (a fresh list: a test may extend it)."""
    return list(TINY_TRAIN)


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory: pytest.TempPathFactory) -> Callable[..., Path]:
    """``tiny_dataset(env="offroad-2ag", *extra)``: a 4-episode collection of ``env`` (10-step episodes, a
    24-cell map for Offroad, random and expert levels, 2 episodes per shard), collected once per distinct
    arguments in this test process. Tests read it; one that changes a dataset copies it first."""
    from marl_vlcm import cli

    made: dict[tuple[str, ...], Path] = {}

    def collect(env: str = "offroad-2ag", *extra: str) -> Path:
        key = (env, *extra)
        if key not in made:
            out = tmp_path_factory.mktemp("tiny-data") / env
            world = ["+overrides.map_size=24"] if env.startswith("offroad") else []
            cli.main(["collect", f"env={env}", f"out_dir={out}", "episodes=4", "+overrides.max_steps=10", *world,
                      "episodes_per_shard=2", "pilot_episodes=0", TWO_LEVELS, *extra])
            made[key] = out
        return made[key]

    return collect


def package_sources(root: Path = PACKAGE) -> dict[str, tuple[str, bool]]:
    """``{module: (source, is_package)}`` of every module under ``root`` (the import tests read them)."""
    def name(path: Path) -> str:
        parts = path.relative_to(root.parent).with_suffix("").parts
        return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)

    return {name(p): (p.read_text(), p.name == "__init__.py") for p in sorted(root.rglob("*.py"))}


def import_from_base(node: ast.ImportFrom, module: str, is_package: bool) -> str:
    """The absolute module that ``from <base> import ...`` in ``module`` names, relative forms resolved."""
    base = node.module or ""
    if not node.level:
        return base
    anchor = (module if is_package else module.rpartition(".")[0]).split(".")
    anchor = anchor[:len(anchor) - node.level + 1]
    return ".".join(anchor + ([base] if base else []))
