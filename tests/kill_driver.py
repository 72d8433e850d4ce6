"""Run ``marl-vlcm <job> ...`` and SIGKILL it at its ``n``-th atomic write (fault-injection tests).

``python tests/kill_driver.py MODE N <job> [key=value ...]``; ``MODE``: ``mid`` (the temp file is half
written, then the process is killed before the rename: a kill during the write), ``after`` (killed right
after the rename, before the next write), ``none`` (no kill). Writes are counted at ``os.replace`` of a
temp file (``.<name>.tmp<pid>...``), which every atomic write of the project ends with; with
``KILL_WRITES_OF=<file name>`` in the environment, only the writes of files of that name count.
"""

from __future__ import annotations

import os
import signal
import sys
from pathlib import Path


def main() -> None:
    mode, n, args = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
    real = os.replace
    calls = [0]
    only = os.environ.get("KILL_WRITES_OF")

    def replace(src, dst, *a, **k):
        if ".tmp" in Path(src).name and only in (None, Path(dst).name):
            calls[0] += 1
            if calls[0] == n and mode == "mid":
                victim = Path(src)
                if victim.is_dir():
                    victim = max(victim.iterdir(), key=lambda p: p.stat().st_size)
                with open(victim, "r+b") as handle:
                    handle.truncate(victim.stat().st_size // 2)
                os.kill(os.getpid(), signal.SIGKILL)
            if calls[0] == n and mode == "after":
                real(src, dst, *a, **k)
                os.kill(os.getpid(), signal.SIGKILL)
        return real(src, dst, *a, **k)

    os.replace = replace
    from marl_vlcm import cli

    cli.main(args)


if __name__ == "__main__":
    main()
