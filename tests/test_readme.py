"""The README's quickstart runs as written: its shell commands, in order, from an empty folder, at a tiny scale.

The commands are read from the README's quickstart blocks (every ```bash block of its "Quickstart" section),
so an edit there is what this test runs. Only the scale changes: each job gets overrides appended (Hydra keeps
the last value of a key) and the splits are swapped for their one-world smoke versions.
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from marl_vlcm import cli

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"

# the splits of the quickstart -> their one-world smoke versions
SPLITS = {"split=id-test": "split=tiny-id", "split=ood-test": "split=tiny-ood", "split=id": "split=tiny-id"}
TINY_TRAIN = ["total_frames=80", "frames_per_batch=40", "env.num_envs=2", "env.max_steps=10",
              "+env.overrides.map_size=24", "algorithm.epochs=1", "algorithm.minibatches=1", "actor.hidden=[8]",
              "eval.episodes=1", "eval.video=false", "logger.wandb=false"]
TINY_PRETRAIN = ["steps=2", "data.clip.horizon=4", "data.clip.clips_per_episode=2", "data.clip.shuffle_buffer=4",
                 "data.workers=0", "batch_size=2", "micro_batch=2", "model.gat_hidden=16", "model.gat_heads=2",
                 "warmup_steps=1", "stats_clips=8", "logger.wandb=false"]
TINY_TASK = "tasks=[{name: offroad-2ag, env: offroad-2ag, split: id, overrides: {map_size: 24}}]"
# job -> overrides that shrink it (appended after the README's own)
TINY = {
    "demo": ["episodes=1", "max_steps=5", "resolution=64"],
    "collect": ["episodes=2", "max_steps=12", "episodes_per_shard=2", "pilot_episodes=1",
                "levels=[{name: random, kind: random}, {name: expert}]"],
    "check-data": [],
    "pretrain": TINY_PRETRAIN,
    "evaluate-critic": ["clips=4", "bootstrap_resamples=20", "adapt_episodes=[0]"],
    "pretrain-mlp": ["steps=2", "batch_size=8"],
    "critic-grid": ["clips=4", "variants=[{name: tiny-lora, overrides: ['model.adapters=lora']}]",
                    "pretrain_overrides=[" + ",".join(f"'{o}'" for o in TINY_PRETRAIN) + "]"],
    "train": TINY_TRAIN,
    "evaluate-policy": ["episodes=1"],
    "compare": [TINY_TASK, "total_frames=80", "frames_per_batch=40", "env.num_envs=2", "env.max_steps=10", "seeds=[0]",
                "eval_episodes=1", "eval_points=1", "reference_episodes=1", "bootstrap_resamples=20",
                "train_overrides=['actor.hidden=[8]','algorithm.epochs=1','algorithm.minibatches=1']"],
    "plot-sweep": [],
    "pipeline": ["id_split=tiny-id", "ood_split=tiny-ood", "episodes=2", "test_episodes=2", "max_steps=12",
                 "pretrain.steps=2", "pretrain.data.clip.horizon=4", "compare.total_frames=80",
                 "compare.frames_per_batch=40", "compare.env.num_envs=2", "compare.env.max_steps=10",
                 "levels=[{name: random, kind: random}, {name: expert}]", f"compare.{TINY_TASK}"],
}


# the research jobs of marl_vlcm/experiments: they run on the benchmarks' run folders, so the README names them
# (its map of the repository) rather than giving them a quickstart step
RESEARCH_JOBS = {"critic-protocol", "pretrain-budget", "rware-curves", "language-ablations", "language-report",
                 "protocol-variants",
                 "compare-tables", "contrast-level", "keep-runs"}


def quickstart_section() -> str:
    """The README's "Quickstart" section, up to the next section."""
    text = README.read_text()
    start = text.index("## Quickstart\n")
    end = text.find("\n## ", start + 1)
    return text[start:end if end >= 0 else len(text)]


def quickstart_commands() -> list[list[str]]:
    """The ``marl-vlcm`` commands of the README's quickstart blocks, in order, continuation lines joined,
    comments cut."""
    blocks = re.findall(r"^```bash\n(.*?)^```", quickstart_section(), re.S | re.M)
    assert blocks, "the README's quickstart has no bash block"
    commands = []
    for line in "".join(blocks).replace("\\\n", " ").splitlines():
        words = shlex.split(line, comments=True)
        if words:
            assert words[0] == "marl-vlcm", f"the quickstart runs marl-vlcm only: {line!r}"
            commands.append(words[1:])
    return commands


def tiny(args: list[str]) -> list[str]:
    """One quickstart command at the test's scale."""
    job, rest = args[0], args[1:]
    rest = [next((new for old, new in SPLITS.items() if arg == old), arg) for arg in rest]
    return [job, *rest, *TINY[job]]


def test_quickstart_covers_every_job() -> None:
    """Every job but the research ones has a quickstart step, at a scale the slow test knows; the research
    jobs are named in the README."""
    jobs = {args[0] for args in quickstart_commands()}
    assert jobs <= set(cli.JOBS), f"quickstart lines of no job: {sorted(jobs - set(cli.JOBS))}"
    core = set(cli.JOBS) - RESEARCH_JOBS
    assert core <= jobs, f"jobs without a quickstart line: {sorted(core - jobs)}"
    assert jobs <= set(TINY), f"quickstart jobs without a tiny scale: {sorted(jobs - set(TINY))}"
    text = README.read_text()
    unnamed = sorted(job for job in RESEARCH_JOBS & set(cli.JOBS) if f"`{job}`" not in text)
    assert not unnamed, f"research jobs the README does not name: {unnamed}"


@pytest.mark.slow
def test_quickstart_runs_in_order(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    for args in quickstart_commands():
        try:
            cli.main(tiny(args))
        except SystemExit as exc:
            raise AssertionError(f"quickstart command failed: marl-vlcm {shlex.join(tiny(args))}") from exc
    for path in ("data/id-train/offroad-2ag/manifest.json", "runs/vlcm/checkpoint/config.json",
                 "runs/train/mlp/summary.json",
                 "runs/compare/results.json", "runs/pipeline/report.md"):
        assert (tmp_path / path).exists(), path


def test_readme_is_a_guide_within_its_limit() -> None:
    """At most 12,000 characters, and no dates or commit hashes: results and their history live elsewhere. It
    maps the repository, says how to contribute and links every page of docs/."""
    text = README.read_text()
    for heading in ("## Quickstart\n", "## Map of the repository\n", "## Contributing\n"):
        assert heading in text, f"README.md lacks {heading.strip()!r}"
    unlinked = [p.name for p in sorted((ROOT / "docs").glob("*.md")) if f"(docs/{p.name})" not in text]
    assert not unlinked, f"docs the README does not link: {unlinked}"
    assert len(text) <= 12_000, f"README.md is {len(text)} characters"
    assert not re.findall(r"\b20\d\d-\d\d-\d\d\b", text), "dates in README.md"
    assert not re.findall(r"\b(?=[0-9a-f]*[a-f])(?=[0-9a-f]*\d)[0-9a-f]{7,40}\b", text), "commit hashes in README.md"
