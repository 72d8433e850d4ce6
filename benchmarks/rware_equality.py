"""Step-for-step equality of ``RwareBatch`` with the reference ``rware`` warehouse over long runs.

Each configuration runs ``--steps`` env steps (spread over ``--worlds`` worlds) with random actions, and
``--expert-steps`` with the noisy scripted team, comparing observations, rewards and dones at every step
(see :func:`marl_vlcm.envs.rware.differential.compare`), in chunks of ``--chunk`` steps with fresh seeds.
``benchmarks/results/rware_equality.json`` is rewritten atomically after every chunk, so a run cut short
records exactly how many steps it compared, and the same command continues it chunk by chunk (chunk ``k``
always uses seeds ``1000 + 100 k``) as long as the batched world's code and the rware and networkx versions
are those recorded (``fingerprint``); otherwise it starts over.

Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/rware_equality.py`` (1,000,000 steps per
configuration by default; the reference steps at about 0.5-2k steps/s on one free core, so a full run takes
hours: run it again to continue).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
from importlib.metadata import version
from pathlib import Path

from marl_vlcm.envs import make_config
from marl_vlcm.envs.rware.differential import Mismatch, compare

from common import RESULTS, write_results

# (label, registered name, overrides): every size / agent count / difficulty family, a larger sensor range,
# request-queue sizes 1 to 8 (through the difficulty) and custom layouts crowded enough for cycles and ties.
CONFIGS = [
    ("tiny-4ag", "rware-tiny-4ag", {}),
    ("tiny-2ag", "rware-tiny-2ag", {}),
    ("small-4ag", "rware-small-4ag", {}),
    ("crowded-8ag-custom", "rware-tiny-4ag", {"layout": "g..x/..../x..x/xxxx", "n_agents": 8,
                                              "difficulty": "hard", "max_steps": 50}),
    ("tiny-2ag-hard", "rware-tiny-2ag-hard", {}),
    ("tiny-4ag-easy-sensor2", "rware-tiny-4ag-easy", {"sensor_range": 2}),
    ("small-2ag-easy", "rware-small-2ag-easy", {}),
    ("medium-4ag-hard", "rware-medium-4ag-hard", {}),
    ("custom-3ag", "rware-tiny-4ag", {"layout": "..g/x.x", "n_agents": 3, "difficulty": "hard", "max_steps": 40}),
]


def fingerprint() -> str:
    """What a recorded chunk depends on: the batched world's source and the reference's versions."""
    root = Path(__file__).resolve().parents[1] / "marl_vlcm" / "envs" / "rware"
    digest = hashlib.sha256()
    for name in ("batch.py", "commit_graph.py", "config.py", "env.py", "differential.py", "expert.py"):
        digest.update((root / name).read_bytes())
    digest.update(f"rware {version('rware')} networkx {version('networkx')}".encode())
    return digest.hexdigest()[:16]


def recorded(args: argparse.Namespace, code: str) -> dict[str, dict]:
    """The configurations of an earlier run of the same code and arguments, by label (empty if none)."""
    path = RESULTS / "rware_equality.json"
    if not path.exists():
        return {}
    old = json.loads(path.read_text())
    if (old.get("fingerprint"), old.get("worlds"), old.get("chunk")) != (code, args.worlds, args.chunk):
        print("recorded results are of other code or arguments: starting over", flush=True)
        return {}
    return {entry["label"]: entry for entry in old["configurations"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1_000_000, help="random-action env steps per configuration")
    parser.add_argument("--expert-steps", type=int, default=20_000, help="noisy-expert env steps per configuration")
    parser.add_argument("--worlds", type=int, default=16)
    parser.add_argument("--chunk", type=int, default=50_000, help="steps compared between two result writes")
    parser.add_argument("--only", nargs="*", help="labels of the configurations to run (default: all)")
    args = parser.parse_args()
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    results = {"command": "OMP_NUM_THREADS=1 python benchmarks/rware_equality.py "
                          f"--steps {args.steps} --expert-steps {args.expert_steps} --worlds {args.worlds} "
                          f"--chunk {args.chunk}",
               "commit": commit, "fingerprint": fingerprint(), "worlds": args.worlds, "chunk": args.chunk,
               "configurations": []}
    before = recorded(args, results["fingerprint"])
    for label, name, overrides in CONFIGS:
        if args.only and label not in args.only:
            if label in before:  # keep what an earlier run compared
                results["configurations"].append(before[label])
            continue
        config = make_config(name, **overrides)
        entry = {"label": label, "world": name, "overrides": overrides}
        results["configurations"].append(entry)
        for policy, steps in (("random", args.steps), ("noisy-expert", args.expert_steps)):
            # in chunks of fresh seeds, recorded after each, so a run cut short keeps what it compared
            done = {"steps": 0, "episodes": 0, "deliveries": 0, "tie_worlds": 0, "equal": True,
                    "seconds": 0.0}
            done.update(before.get(label, {}).get(policy, {}))
            entry[policy] = done
            if not done["equal"]:
                print(label, policy, "recorded a mismatch:", done["error"], flush=True)
                continue
            chunks = -(-steps // args.chunk)
            # chunks already compared; a record without the count is complete or made of full chunks
            first = done.setdefault("chunks", chunks if done["steps"] >= steps else done["steps"] // args.chunk)
            for chunk in range(first, chunks):
                per_world = -(-min(args.chunk, steps - chunk * args.chunk) // args.worlds)
                try:
                    report = compare(config, args.worlds, per_world, policy=policy, seed=1000 + 100 * chunk)
                except Mismatch as error:
                    done.update(equal=False, error=str(error))
                    write_results("rware_equality", results)
                    break
                for key in ("steps", "episodes", "deliveries", "tie_worlds"):
                    done[key] += getattr(report, key)
                done["seconds"] = round(done["seconds"] + report.seconds, 1)
                done["chunks"] = chunk + 1
                write_results("rware_equality", results)
            write_results("rware_equality", results)
            print(label, policy, done, flush=True)


if __name__ == "__main__":
    main()
