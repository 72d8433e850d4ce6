"""What the repository may hold: no symlinks, no weights of a finished run, no file over 1 MiB but the
allow-listed ones, and at most :data:`MAX_FILES` files (a repository of code: run folders keep what their
readers read, ``marl-vlcm keep-runs``)."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path, PurePosixPath

import pytest

ROOT = Path(__file__).resolve().parents[1]
MAX_BYTES = 1 << 20  # 1 MiB
MAX_FILES = 1500
# the tracked files allowed over MAX_BYTES, each named, and why
LARGE_FILES = frozenset({
    # the critic comparison's report (benchmarks/README.md, "Does a pretrained critic help MAPPO?"): one
    # self-contained page, its plots embedded, and the results it is made of, which `marl-vlcm compare-tables`
    # and tests/test_compare.py read
    "benchmarks/results/compare-paper/report.html",
    "benchmarks/results/compare-paper/results.json",
    # the weights of the pretrained MA-VLCMs that compare-paper's grid loads (its records hold their
    # fingerprints; docs/compare.md's command): the critic protocol's runs at the chosen budget ...
    "benchmarks/runs/critic_protocol/runs-causal/tiny4tok-s2400-mc-hint-off-seed0/checkpoint/model.safetensors",
    "benchmarks/runs/critic_protocol/runs-causal/tiny4tok-s2400-mc-hint-off-seed1/checkpoint/model.safetensors",
    "benchmarks/runs/critic_protocol/runs-causal/tiny4tok-s2400-mc-hint-off-seed2/checkpoint/model.safetensors",
    # ... and the language ablations' vlcm runs (the critics of its language tasks)
    "benchmarks/runs/language/vlcm/seed0/checkpoint/model.safetensors",
    "benchmarks/runs/language/vlcm/seed1/checkpoint/model.safetensors",
    "benchmarks/runs/language/vlcm/seed2/checkpoint/model.safetensors",
    # the prompt-swap rows (every test clip under every prompt of its family) that `marl-vlcm language-report`
    # reads to make results/language_ablations.*, of each critic and seed
    "benchmarks/runs/language/vlcm/seed0/evaluation/prompt_swap.csv",
    "benchmarks/runs/language/vlcm/seed1/evaluation/prompt_swap.csv",
    "benchmarks/runs/language/vlcm/seed2/evaluation/prompt_swap.csv",
    "benchmarks/runs/language/constant/seed0/evaluation/prompt_swap.csv",
    "benchmarks/runs/language/constant/seed1/evaluation/prompt_swap.csv",
    "benchmarks/runs/language/constant/seed2/evaluation/prompt_swap.csv",
    "benchmarks/runs/language/mlp-code/seed0/evaluation/prompt_swap.csv",
    "benchmarks/runs/language/mlp-code/seed1/evaluation/prompt_swap.csv",
    "benchmarks/runs/language/mlp-code/seed2/evaluation/prompt_swap.csv",
    "benchmarks/runs/language/mlp/seed0/evaluation/prompt_swap.csv",
    "benchmarks/runs/language/mlp/seed1/evaluation/prompt_swap.csv",
    "benchmarks/runs/language/mlp/seed2/evaluation/prompt_swap.csv",
})


def tracked_files() -> list[tuple[str, str]]:
    """``(mode, path)`` of every file git tracks here; skips outside a git checkout (e.g. an sdist)."""
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    out = subprocess.run(["git", "ls-files", "-s"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    return [(line.split()[0], line.split("\t", 1)[1]) for line in out.splitlines()]


def tracked_sizes() -> dict[str, int]:
    """``{path: bytes}`` of the tracked files in the work tree (a tracked file deleted there is left out)."""
    sizes = {}
    for _, path in tracked_files():
        try:
            sizes[path] = os.lstat(ROOT / path).st_size
        except FileNotFoundError:
            continue
    return sizes


def large_files(sizes: dict[str, int]) -> list[str]:
    """The files over :data:`MAX_BYTES` that :data:`LARGE_FILES` does not allow, with their sizes."""
    return [f"{path} ({size:,} bytes)" for path, size in sorted(sizes.items())
            if size > MAX_BYTES and path not in LARGE_FILES]


def finished_run_weights(paths: set[str]) -> list[str]:
    """The ``*.pt`` files inside a finished run: a folder whose ``summary.json`` is among ``paths``."""
    return sorted(p for p in paths if p.endswith(".pt")
                  and any((parent / "summary.json").as_posix() in paths for parent in PurePosixPath(p).parents))


def test_no_symlinks_are_tracked() -> None:
    links = [path for mode, path in tracked_files() if mode == "120000"]
    assert not links, f"symlinks committed (they point outside the clone): {links}"


def test_finished_runs_keep_no_checkpoint() -> None:
    """An unfinished long run commits its latest ``checkpoint.pt`` only; a finished one (``summary.json``
    written) keeps its summary and records, not its weights."""
    paths = {path for _, path in tracked_files()}
    finished = [p for p in paths
                if p.endswith("/checkpoint.pt") and p.replace("checkpoint.pt", "summary.json") in paths]
    stages = [p for p in paths if "/checkpoints/" in p and p.startswith("benchmarks/runs/")]
    assert not finished, f"checkpoints of finished runs committed: {finished}"
    assert not stages, f"stage checkpoints of long runs committed: {stages}"


def test_no_file_is_over_1_mib_but_the_allowed_ones() -> None:
    """A file over 1 MiB is a run's artefact or data, not code: allow it in :data:`LARGE_FILES` (named, with
    the reader that needs it) or keep it out (``marl-vlcm keep-runs`` keeps what the readers read)."""
    large = large_files(tracked_sizes())
    assert not large, f"files over {MAX_BYTES:,} bytes that LARGE_FILES does not allow: {large}"


def test_finished_runs_keep_no_weights() -> None:
    """No ``*.pt`` (resume state, stage checkpoint or any other) inside a finished run, a folder whose
    ``summary.json`` is tracked: an unfinished run alone keeps its latest resume state."""
    weights = finished_run_weights({path for _, path in tracked_files()})
    assert not weights, f"*.pt files of finished runs committed: {weights}"


def test_the_weights_rule_sees_every_file_inside_a_finished_run() -> None:
    paths = {"r/seed0/summary.json", "r/seed0/trainer_state.pt", "r/seed0/checkpoints/frames_1.pt",
             "r/seed1/checkpoint.pt", "tests/data/policy.pt"}
    assert finished_run_weights(paths) == ["r/seed0/checkpoints/frames_1.pt", "r/seed0/trainer_state.pt"]


def test_the_repository_holds_at_most_1500_files() -> None:
    """A repository of code: run folders keep the few files their readers read (``marl-vlcm keep-runs``)."""
    count = len(tracked_files())
    assert count <= MAX_FILES, f"{count} files tracked; at most {MAX_FILES} (benchmarks/README.md, \"Run folders\")"
