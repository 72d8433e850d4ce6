"""Layers point one way: ``envs`` knows nothing of the dataset layer, ``critics``, ``algorithms`` or ``jobs``;
``data`` knows nothing of ``critics``, ``algorithms`` or ``jobs``; critics know nothing of ``algorithms`` or
``jobs``, and no critic package imports another; no core job (a module behind ``marl-vlcm <job>`` outside the
experiments wing) imports another job. Checked on the source with ``ast``, so an import inside a function
counts as much as one at the top.

The wing's jobs (``marl_vlcm.experiments``) may build on one another (``pretrain-budget`` runs
``critic-protocol``'s plan per budget and pairs the budgets as ``protocol-variants`` does): no run of a core
job imports them (``tests/test_imports.py``), so no run's code record (``code.json``) lists them."""

from __future__ import annotations

import ast

import pytest

from marl_vlcm.cli import JOBS

from conftest import import_from_base, package_sources

ENVS_MUST_NOT_IMPORT = ("marl_vlcm.data", "marl_vlcm.critics", "marl_vlcm.algorithms", "marl_vlcm.jobs")
DATA_MUST_NOT_IMPORT = ("marl_vlcm.critics", "marl_vlcm.algorithms", "marl_vlcm.jobs")
CRITICS_MUST_NOT_IMPORT = ("marl_vlcm.algorithms", "marl_vlcm.jobs")


def imported_modules(source: str, module: str, is_package: bool = False) -> set[str]:
    """Every module ``module``'s source imports (``from a import b`` counts ``a`` and ``a.b``)."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = import_from_base(node, module, is_package)
            found.add(base)
            found.update(f"{base}.{alias.name}" for alias in node.names)
    return found


def within(module: str, prefix: str) -> bool:
    return module == prefix or module.startswith(prefix + ".")


def critic_package(module: str, packages: set[str]) -> str | None:
    """The critic package (``marl_vlcm.critics.<name>``, one of ``packages``) that ``module`` lies in or names."""
    return next((p for p in packages if within(module, p)), None)


def violations(sources: dict[str, tuple[str, bool]], jobs: set[str]) -> list[str]:
    """``importer -> imported`` pairs that break the layers, for sources ``{module: (text, is_package)}``."""
    bad = []
    critic_packages = {m for m, (_, is_package) in sources.items()
                       if is_package and m.startswith("marl_vlcm.critics.") and m.count(".") == 2}
    for module, (text, is_package) in sorted(sources.items()):
        imports = imported_modules(text, module, is_package)
        for layer, forbidden in (("marl_vlcm.envs", ENVS_MUST_NOT_IMPORT), ("marl_vlcm.data", DATA_MUST_NOT_IMPORT),
                                 ("marl_vlcm.critics", CRITICS_MUST_NOT_IMPORT)):
            if within(module, layer):
                bad += [f"{module} -> {m}" for m in sorted(imports) if any(within(m, p) for p in forbidden)]
        own = critic_package(module, critic_packages)
        if own is not None:
            bad += [f"{module} -> {m}" for m in sorted(imports)
                    if critic_package(m, critic_packages) not in (None, own)]
        if module in jobs:
            bad += [f"{module} -> {m}" for m in sorted(imports & (jobs - {module}))]
    return bad


def core_jobs() -> set[str]:
    """The modules of the jobs outside the experiments wing."""
    return {m for m in JOBS.values() if not within(m, "marl_vlcm.experiments")}


def test_layers_point_one_way() -> None:
    sources = package_sources()
    assert "marl_vlcm.envs.torchrl_env" in sources and set(JOBS.values()) <= set(sources)
    assert {"marl_vlcm.data.clips", "marl_vlcm.critics.mlp.pretrain", "marl_vlcm.critics.vlcm.trainer"} <= set(sources)
    assert {"marl_vlcm.jobs.train", "marl_vlcm.jobs.evaluate_critic"} <= core_jobs() < set(JOBS.values())
    assert violations(sources, core_jobs()) == []


def test_layer_check_catches_each_kind_of_violation() -> None:
    """The checker itself: absolute, relative and function-level imports are all caught."""
    jobs = {"marl_vlcm.jobs.a", "marl_vlcm.jobs.b"}
    sources = {
        "marl_vlcm.envs.x": ("def f():\n    from marl_vlcm.critics.registry import WorldInfo\n", False),
        "marl_vlcm.envs.y": ("from ..algorithms import mappo\n", False),
        "marl_vlcm.envs.z": ("import marl_vlcm.keys\nfrom marl_vlcm.envs import info\n", False),
        "marl_vlcm.envs.w": ("from marl_vlcm.data import Episode\n", False),
        "marl_vlcm.data.clips": ("from marl_vlcm.envs.info import world_family\nfrom .episodes import Episode\n"
                                 "def f():\n    from marl_vlcm.critics.vlcm import config\n", False),
        "marl_vlcm.critics.a": ("", True),
        "marl_vlcm.critics.a.model": ("from marl_vlcm.critics.base import Critic\nfrom . import config\n"
                                      "from marl_vlcm.data import ClipConfig\n", False),
        "marl_vlcm.critics.b": ("", True),
        "marl_vlcm.critics.b.fit": ("def f():\n    from marl_vlcm.critics.a.model import read\n"
                                    "    from marl_vlcm.algorithms.value_quality import spearman\n", False),
        "marl_vlcm.jobs.a": ("from marl_vlcm.jobs import b\n", False),
        "marl_vlcm.jobs.b": ("from marl_vlcm.jobs.train_config import EnvConfig\n", False),
    }
    assert violations(sources, jobs) == ["marl_vlcm.critics.b.fit -> marl_vlcm.algorithms.value_quality",
                                         "marl_vlcm.critics.b.fit -> marl_vlcm.algorithms.value_quality.spearman",
                                         "marl_vlcm.critics.b.fit -> marl_vlcm.critics.a.model",
                                         "marl_vlcm.critics.b.fit -> marl_vlcm.critics.a.model.read",
                                         "marl_vlcm.data.clips -> marl_vlcm.critics.vlcm",
                                         "marl_vlcm.data.clips -> marl_vlcm.critics.vlcm.config",
                                         "marl_vlcm.envs.w -> marl_vlcm.data",
                                         "marl_vlcm.envs.w -> marl_vlcm.data.Episode",
                                         "marl_vlcm.envs.x -> marl_vlcm.critics.registry",
                                         "marl_vlcm.envs.x -> marl_vlcm.critics.registry.WorldInfo",
                                         "marl_vlcm.envs.y -> marl_vlcm.algorithms",
                                         "marl_vlcm.envs.y -> marl_vlcm.algorithms.mappo",
                                         "marl_vlcm.jobs.a -> marl_vlcm.jobs.b"]


def test_world_info_carries_what_a_critic_reads() -> None:
    """Family, time limit, observation layout, frame size and prompts come from the env layer."""
    from marl_vlcm.envs import make
    from marl_vlcm.envs.info import ObservationLayout
    from marl_vlcm.envs.torchrl_env import make_train_env, world_info

    overrides = {"map_size": 24, "max_steps": 10}
    env = make_train_env("offroad-3ag", 1, bev_resolution=64, **overrides)
    info = world_info(env, "offroad-3ag", overrides)
    assert (info.family, info.time_limit, info.frame_resolution) == ("offroad", 10, 64)
    assert info.layout == ObservationLayout(own=13, per_other=4, position=(0, 1), heading=(2, 3), speed=4)
    assert info.obs_dim == info.layout.own + info.layout.others(3) + 25  # + the 5x5 terrain patch
    unhinted = {**overrides, "planner_hint": False}  # the layout follows the overrides
    info = world_info(make_train_env("offroad-3ag", 1, **unhinted), "offroad-3ag", unhinted)
    assert info.layout.own == 10 and info.obs_dim == 10 + info.layout.others(3) + 25
    world = make("offroad-3ag", **overrides)
    world.reset(seed=5)
    assert info.prompt(5) == world.prompt
    rware = world_info(make_train_env("rware-tiny-2ag", 1), "rware-tiny-2ag")
    assert (rware.family, rware.time_limit, rware.layout) == ("rware", 500, ObservationLayout(own=8, position=(0, 1)))
    assert rware.frame_resolution is None


def test_graph_features_drop_the_declared_per_other_block() -> None:
    import torch

    from marl_vlcm.critics.vlcm.model import graph_features, world_layout
    from marl_vlcm.envs.info import ObservationLayout

    obs = torch.arange(13 + 8 + 25, dtype=torch.float32)[None].expand(3, -1)  # offroad, 3 robots
    nodes, edges = graph_features(obs, world_layout("offroad-3ag"), 3)
    assert torch.equal(nodes, torch.cat([obs[:, :13], obs[:, 21:]], -1)) and edges.shape == (3, 3, 7)
    nodes, edges = graph_features(obs, ObservationLayout(own=8), 3)
    assert torch.equal(nodes, obs) and edges.shape == (3, 3, 0)
    assert world_layout("not-a-world") is None
    with pytest.raises(ValueError, match="pose columns"):
        ObservationLayout(own=2, position=(0, 5))


def test_tiny_tokenizer_comes_from_the_shipped_corpus_without_building_a_world(monkeypatch) -> None:
    import hashlib
    import json

    import marl_vlcm.envs
    from marl_vlcm.critics.vlcm import backbones
    from marl_vlcm.envs import registry

    def no_world(*args, **kwargs):
        raise AssertionError("the tiny tokenizer built a world")

    monkeypatch.setattr(registry, "make", no_world)
    monkeypatch.setattr(marl_vlcm.envs, "make", no_world)
    tokenizer = backbones.tiny_tokenizer()
    text = backbones.TINY_CORPUS.read_bytes()
    assert backbones.tiny_corpus_sha256() == hashlib.sha256(text).hexdigest()
    assert len(backbones.tiny_corpus()) == text.count(b"\n") == 23
    # the vocabulary every tiny-backbone checkpoint so far was trained with
    vocab = json.dumps(tokenizer.get_vocab(), sort_keys=True).encode()
    assert (len(tokenizer), hashlib.sha256(vocab).hexdigest()[:16]) == (513, "ca19b4a845e76090")
