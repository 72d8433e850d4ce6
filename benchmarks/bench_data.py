"""MA-VLCM dataset: collection speed, bytes per frame, the return spectrum and clip-loader throughput.

1. Collects ``rware-tiny-2ag`` and ``offroad-3ag`` with the default five levels at 64 px and 384 px
   (``marl-vlcm collect``; episodes/s per world and level, PNG bytes per frame, a return-spectrum plot
   beside each manifest).
2. Streams H=32 clips (with their bootstrap clips) from both worlds through ``clip_loader`` with 2
   workers, at each resolution, and measures clips/s.
3. Measures the consumption rate of a training step on the tiny backbone (visual tokens of every clip
   frame, the language model over ``[prompt]([frame][obs]) x 32``, backward) on the same batches, and
   prints the loader / consumer ratio (target >= 3). Measured one after the other, not concurrently.

Run: ``.venv/bin/python benchmarks/bench_data.py [--episodes 20]`` (writes ``benchmarks/results/data.json``).
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import torch

from common import write_results
from marl_vlcm import cli
from marl_vlcm.critics.vlcm.backbones import load_backbone
from marl_vlcm.critics.vlcm.dataset import ClipConfig, clip_loader
from marl_vlcm.plots import plot_return_spectrum

ROOT = Path(__file__).resolve().parents[1]
WORLDS = ("rware-tiny-2ag", "offroad-3ag")
RESOLUTIONS = (64, 384)


def collect(world: str, resolution: int, episodes: int, out: Path) -> dict:
    shutil.rmtree(out, ignore_errors=True)
    cli.main(["collect", f"env={world}", f"episodes={episodes}", f"resolution={resolution}", f"out_dir={out}"])
    return json.loads((out / "manifest.json").read_text())


def loader_rate(sources: list[str], batches: int, workers: int = 2, batch_size: int = 8) -> float:
    """Clips/s of the loader after its first batch (worker start-up excluded)."""
    cfg = ClipConfig(horizon=32, convention="causal", clips_per_episode=16, shuffle_buffer=64)
    loader = clip_loader(sources, cfg, batch_size=batch_size, workers=workers)
    clips, start = 0, None
    while clips < batches * batch_size:
        for batch in loader:
            if start is None:
                start = time.perf_counter()
                continue
            clips += batch.batch_size[0]
            if clips >= batches * batch_size:
                break
    return clips / (time.perf_counter() - start)


def consumer_rate(sources: list[str], steps: int) -> float:
    """Clips/s of fwd+bwd training steps of the tiny backbone on loader batches (batch 8, H=32)."""
    torch.manual_seed(0)
    backbone = load_backbone("tiny")
    head = torch.nn.Linear(backbone.hidden_size, 1)
    optimizer = torch.optim.AdamW([*backbone.parameters(), *head.parameters()], lr=1e-4)
    cfg = ClipConfig(horizon=32, convention="causal", clips_per_episode=16, shuffle_buffer=0)
    batches = []
    for batch in clip_loader(sources, cfg, batch_size=8, workers=0):
        batches.append(batch)
        if len(batches) == steps + 1:
            break
    prompt = backbone.tokenizer(batches[0]["prompt"][0], return_tensors="pt").input_ids
    clips = 0
    for i, batch in enumerate(batches):
        if i == 1:
            start = time.perf_counter()
        frames = batch["frames"]  # [B, H, 3, r, r]
        b, h = frames.shape[:2]
        tokens = backbone.frame_tokens(frames.flatten(0, 1)).view(b, h, -1, backbone.hidden_size)
        with torch.no_grad():  # the EMA target's bootstrap clip
            backbone.frame_tokens(batch["bootstrap", "frames"].flatten(0, 1))
        obs = torch.zeros(b, h, 1, backbone.hidden_size)
        sequence = torch.cat([backbone.embed(prompt).expand(b, -1, -1),
                              torch.cat([tokens, obs], 2).flatten(1, 2)], 1)
        value = head(backbone.hidden_states(sequence)[:, -1]).squeeze(-1)
        loss = (value - batch["return_h"]).square().mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        clips += b if i else 0
    return clips / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20, help="episodes per world (4 per level)")
    parser.add_argument("--batches", type=int, default=40, help="loader batches of 8 clips to time")
    parser.add_argument("--steps", type=int, default=8, help="consumer training steps to time")
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "bench_data")
    args = parser.parse_args()
    results: dict = {"episodes": args.episodes, "collection": {}, "loader": {}}
    spectra = {}
    for resolution in RESOLUTIONS:
        dirs = []
        for world in WORLDS:
            out = args.out / f"{world}-{resolution}px"
            manifest = collect(world, resolution, args.episodes, out)
            dirs.append(str(out))
            results["collection"][f"{world}@{resolution}"] = {
                "bytes_per_frame": manifest["bytes_per_frame"], "frames": manifest["frames"],
                "levels": {lv["name"]: {"mean": lv["mean"], "std": lv["std"], "episodes_per_s": lv["episodes_per_s"]}
                           for lv in manifest["levels"]}}
            if resolution == RESOLUTIONS[0]:
                records = [r for p in sorted(out.glob("shard-*.json")) for r in json.loads(p.read_text())["episodes"]]
                spectra[world] = ([lv["name"] for lv in manifest["levels"]], records)
        loader = loader_rate(dirs, args.batches)
        consumer = consumer_rate(dirs, args.steps)
        results["loader"][f"{resolution}px"] = {"loader_clips_per_s": loader, "consumer_clips_per_s": consumer,
                                                "ratio": loader / consumer}
        print(f"{resolution}px: loader {loader:.1f} clips/s (2 workers), tiny-backbone training step "
              f"{consumer:.1f} clips/s, ratio {loader / consumer:.1f}x (target >= 3)")
    plot_return_spectrum(spectra, ROOT / "benchmarks" / "results" / "data_return_spectrum.png")
    print("\n| world | px | level | return | episodes/s | bytes/frame |\n|---|---|---|---|---|---|")
    for key, entry in results["collection"].items():
        world, px = key.split("@")
        for name, lv in entry["levels"].items():
            print(f"| {world} | {px} | {name} | {lv['mean']:.2f} ± {lv['std']:.2f} | {lv['episodes_per_s']:.2f} | "
                  f"{entry['bytes_per_frame']:.0f} |")
    print(f"wrote {write_results('data', results)}")


if __name__ == "__main__":
    main()
