"""Copy what a fresh clone needs of a long benchmark's run folders into a folder tracked by git.

The top-level ``runs/`` is not tracked, so a long grid that spans sittings keeps its run folders in
``benchmarks/runs/`` (benchmarks/README.md, "Run folders"). For each run folder under ``SRC`` (a folder
holding a ``summary.json``, ``trainer_state.pt`` or ``checkpoint.pt``, not inside another run folder):

* a **finished** run (every ``--done`` file exists) keeps its logs, records, summaries and evaluations, not
  its resume state (``checkpoint.pt``, ``trainer_state.pt``) and, without ``--models``, not its model
  (``checkpoint/``); ``--models [GLOB ...]`` keeps the pretrained critics a later grid loads, of every run
  or of the runs whose path under ``SRC`` matches a pattern (a ``checkpoint/`` folder of a tiny MA-VLCM is
  about 2 MB);
* an **unfinished** run keeps its latest resume state too, so the grid's command resumes it.

Run records (``protocol.json``, ``compare_run.json``, ``grid_run.json``) are written with the checkout's paths
as ``<checkout>/...`` (``marl_vlcm.grid.portable``), so a clone at another path reuses the finished runs.
Stage checkpoints (``checkpoints/``) are never kept. A finished run's resume state left in ``DST`` by an
earlier copy is removed. Files are written atomically. To continue from a fresh clone, copy ``DST`` back to
``SRC`` (``cp -r DST/. SRC/``) and run the grid's command.

``python tools/keep_runs.py runs/critic_protocol/runs-causal benchmarks/runs/critic_protocol/runs-causal
--done summary.json evaluation/evaluation.json --models 'tiny4tok-s1200-*'``
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import os
import shutil
import sys
from pathlib import Path

from marl_vlcm.grid import portable

RESUME_STATE = ("checkpoint.pt", "trainer_state.pt")
RECORDS = ("protocol.json", "compare_run.json", "grid_run.json")
MODEL = "checkpoint"
STAGES = "checkpoints"
MARKERS = ("summary.json", *RESUME_STATE)


def run_folders(src: Path) -> list[Path]:
    """The run folders under ``src``, outermost only, sorted."""
    found = sorted({p.parent for marker in MARKERS for p in src.rglob(marker)})
    return [run for run in found if not any(other in run.parents for other in found)]


def kept_files(run: Path, finished: bool, models: bool) -> list[Path]:
    """The files of ``run`` to keep (relative to it)."""
    dropped_dirs = {STAGES} | ({MODEL} if finished and not models else set())
    out = []
    for path in sorted(run.rglob("*")):
        relative = path.relative_to(run)
        if not path.is_file() or relative.parts[0] in dropped_dirs or path.name.startswith("."):
            continue
        if finished and relative.name in RESUME_STATE and len(relative.parts) == 1:
            continue
        out.append(relative)
    return out


def keep(src: Path, dst: Path, done: list[str], models: list[str] | None) -> dict[str, list[str]]:
    """Copy the kept files of every run folder under ``src`` to ``dst``; ``{"finished", "unfinished"}``.
    ``models``: the patterns of the runs whose model is kept (``[]``: every run; ``None``: none)."""
    report: dict[str, list[str]] = {"finished": [], "unfinished": []}
    for run in run_folders(src):
        finished = all((run / file).is_file() for file in done)
        name = str(run.relative_to(src))
        model = models is not None and (not models or any(fnmatch.fnmatch(name, p) for p in models))
        target = dst / run.relative_to(src)
        for relative in kept_files(run, finished, model):
            out = target / relative
            out.parent.mkdir(parents=True, exist_ok=True)
            tmp = out.with_name(f".{out.name}.tmp")
            if relative.name in RECORDS and len(relative.parts) == 1:
                tmp.write_text(json.dumps(portable(json.loads((run / relative).read_text())), indent=1))
            else:
                shutil.copy2(run / relative, tmp)
            os.replace(tmp, out)
        if finished:  # resume state an earlier copy kept while the run was unfinished
            for state in RESUME_STATE:
                (target / state).unlink(missing_ok=True)
            if not model and (target / MODEL).is_dir():
                shutil.rmtree(target / MODEL)
        report["finished" if finished else "unfinished"].append(name)
    return report


def main(argv: list[str] | None = None) -> dict[str, list[str]]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("src", type=Path, help="the grid's run folders (e.g. runs/compare-paper)")
    parser.add_argument("dst", type=Path, help="the tracked copy (e.g. benchmarks/runs/compare-paper)")
    parser.add_argument("--done", nargs="+", default=["summary.json"],
                        help="files (relative to a run folder) that all exist once the run is finished")
    parser.add_argument("--models", nargs="*", default=None, metavar="GLOB",
                        help="keep finished runs' checkpoint/ model folders (of the runs matching a pattern; none "
                             "given: of every run)")
    args = parser.parse_args(argv)
    if not args.src.is_dir():
        raise SystemExit(f"{args.src} is not a folder")
    if args.dst.resolve() == args.src.resolve() or args.src.resolve() in args.dst.resolve().parents:
        raise SystemExit(f"dst {args.dst} is src {args.src} or inside it; valid: a folder outside it")
    report = keep(args.src, args.dst, args.done, args.models)
    print(f"{len(report['finished'])} finished and {len(report['unfinished'])} unfinished runs kept in {args.dst}"
          + (f"; unfinished: {', '.join(report['unfinished'])}" if report["unfinished"] else ""), file=sys.stderr)
    return report


if __name__ == "__main__":
    main()
