"""Run the fault-injection suite (the tests marked ``faults``: the default subset and the ``slow`` matrix) and
record how many fault cases ran and how many held, per kind, in ``benchmarks/results/faults.json``.

    python benchmarks/bench_faults.py            # both subsets (the full matrix takes ~15-25 min on 2 cores)
    python benchmarks/bench_faults.py --default  # the default subset only (keeps a recorded slow section)
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import RESULTS, write_results  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
KINDS = {"killed": "SIGKILL / interruption", "corruption": "corrupt data", "loader": "corrupt data",
         "corrupt": "corrupt data", "divergence": "non-finite values", "full_disk": "full disk / clear messages",
         "full_tmpfs": "full disk / clear messages", "stale": "stale temp files", "rejected": "validation and resume",
         "restart": "SIGKILL / interruption", "non_finite": "non-finite values", "nan_at": "non-finite values"}


def kind(name: str) -> str:
    return next((label for key, label in KINDS.items() if key in name), "other")


def run(marker: str) -> tuple[list[dict], float]:
    """Run the fault cases of the ``marker`` subset; one dict per case (name, outcome, seconds)."""
    with tempfile.TemporaryDirectory() as tmp:
        report = Path(tmp) / "report.xml"
        start = time.perf_counter()
        subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:xdist", "-p", "no:cacheprovider",
                        "tests", "-m", f"faults and ({marker})", f"--junitxml={report}"], cwd=ROOT)
        wall = time.perf_counter() - start
        cases = []
        for case in ET.parse(report).getroot().iter("testcase"):
            outcome = ("failed" if case.find("failure") is not None or case.find("error") is not None
                       else "skipped" if case.find("skipped") is not None else "held")
            cases.append({"name": case.get("name"), "outcome": outcome, "seconds": float(case.get("time", 0))})
    return cases, wall


def summary(cases: list[dict], wall: float) -> dict:
    by_kind: dict[str, dict[str, int]] = {}
    for case in cases:
        entry = by_kind.setdefault(kind(case["name"]), {"ran": 0, "held": 0})
        entry["ran"] += case["outcome"] != "skipped"
        entry["held"] += case["outcome"] == "held"
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout
    return {"commit": commit.strip(), "ran": sum(c["outcome"] != "skipped" for c in cases),
            "held": sum(c["outcome"] == "held" for c in cases),
            "skipped": sum(c["outcome"] == "skipped" for c in cases), "wall_s": round(wall, 1), "by_kind": by_kind,
            "failed": [c["name"] for c in cases if c["outcome"] == "failed"], "cases": cases}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--default", action="store_true", help="run the default subset only")
    args = parser.parse_args()
    results = {"command": "python benchmarks/bench_faults.py" + (" --default" if args.default else "")}
    results["default"] = summary(*run("not slow"))
    if not args.default:
        results["slow"] = summary(*run("slow"))
    elif (RESULTS / "faults.json").is_file():
        previous = json.loads((RESULTS / "faults.json").read_text())
        if "slow" in previous:
            results["slow"] = previous["slow"]
    path = write_results("faults", results)
    for name in ("default", "slow"):
        if name in results:
            r = results[name]
            print(f"{name}: {r['held']}/{r['ran']} fault cases held ({r['skipped']} skipped) in {r['wall_s']} s")
    print(f"-> {path}")


if __name__ == "__main__":
    main()
