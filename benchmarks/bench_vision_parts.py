"""The frozen pretrained parts' own cost on this CPU: EfficientNet-Lite0 frames per second at each resolution and
cut tried, beside the ``tiny-4tok`` SigLIP tower, and all-MiniLM-L6-v2's seconds per distinct prompt.

Each choice runs the frozen part's forward (``FrozenVision``: resize, normalise, the cut tower, pooling) on
batches of ``--batch`` random 64 px frames, ``--repeats`` times after a warm-up, all choices alternating in one
process on ``--threads`` threads. A MAPPO batch at ``preset=offroad`` is 19,200 frames, each through the tower
once, so the seconds of one batch are ``19200 / frames_per_s``.

Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_vision_parts.py --threads 1`` (writes
``benchmarks/results/vision_parts.json``).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from common import write_results

CHOICES = [(32, "stage5"), (32, "head"), (48, "stage5"), (64, "stage4"), (64, "stage5"), (64, "head")]
BATCH_FRAMES = 19200  # preset=offroad's frames per MAPPO iteration


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    from marl_vlcm.critics.vlcm.backbones import load_backbone
    from marl_vlcm.critics.vlcm.modular import FrozenText, FrozenVision

    parts = {f"efficientnet-lite0 {r}px {cut}": FrozenVision(r, cut, 4) for r, cut in CHOICES}
    siglip = load_backbone("tiny-4tok")
    generator = torch.Generator().manual_seed(0)
    frames = torch.randint(0, 256, (args.batch, 3, 64, 64), dtype=torch.uint8, generator=generator)
    calls = {name: (lambda p=p: p(frames)) for name, p in parts.items()}
    calls["tiny-4tok SigLIP tower"] = lambda: siglip.frame_tokens(frames)
    seconds: dict[str, list[float]] = {name: [] for name in calls}
    with torch.inference_mode():
        for i in range(args.repeats + 1):  # round 0 warms up
            for name, call in calls.items():
                start = time.perf_counter()
                call()
                if i:
                    seconds[name].append(time.perf_counter() - start)
    results = {}
    for name, s in seconds.items():
        rate = args.batch / float(np.median(s))
        results[name] = {"frames_per_s": rate, "seconds_per_batch_of_19200": BATCH_FRAMES / rate,
                         "channels": parts[name].channels if name in parts else int(siglip.hidden_size),
                         "seconds": s}
        print(f"{name}: {rate:.0f} frames/s, {BATCH_FRAMES / rate:.1f} s per 19,200 frames")
    text = FrozenText()
    prompts = [f"Three Jackal robots must each drive to their own goal while staying out of the {side}ern half."
               for side in ("north", "south", "east", "west")]
    start = time.perf_counter()
    for prompt in prompts:
        text(prompt)
    per_prompt = (time.perf_counter() - start) / len(prompts)
    results["minilm per distinct prompt"] = {"seconds": per_prompt}
    print(f"all-MiniLM-L6-v2: {per_prompt * 1000:.0f} ms per distinct prompt (then cached)")
    path = write_results("vision_parts", {"threads": args.threads, "batch": args.batch, "repeats": args.repeats,
                                          "parts": results})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
