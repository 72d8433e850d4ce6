"""MA-VLCM dataset: collection speed, bytes per frame, the return spectrum and clip-loader throughput.

1. Collects ``rware-tiny-2ag`` and ``offroad-3ag`` with the default five levels at 64 px and 384 px
   (``marl-vlcm collect``; episodes/s per world and level, PNG bytes per frame, a return-spectrum plot
   beside each manifest).
2. Streams H=32 clips (with their bootstrap clips) from both worlds through ``clip_loader`` with 2
   workers, frames resized in the workers to the tiny backbone's 64 px, and measures clips/s.
3. Measures the consumption rate of the tiny MA-VLCM trainer's step (``VlcmTrainer.loss`` with its EMA
   bootstrap forward, backward, AdamW) on the same clips, and prints the loader / consumer ratio. Measured
   one after the other, not concurrently (2 cores).

Run: ``.venv/bin/python benchmarks/bench_data.py [--episodes 20]`` (writes ``benchmarks/results/data.json``).
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

from marl_vlcm import cli
from marl_vlcm.data import ClipConfig, clip_loader
from marl_vlcm.plots import plot_return_spectrum

from common import write_results

ROOT = Path(__file__).resolve().parents[1]
WORLDS = ("rware-tiny-2ag", "offroad-3ag")
RESOLUTIONS = (64, 384)


def collect(world: str, resolution: int, episodes: int, out: Path, reuse: bool) -> dict:
    if reuse and (out / "manifest.json").exists():
        return json.loads((out / "manifest.json").read_text())
    shutil.rmtree(out, ignore_errors=True)
    cli.main(["collect", f"env={world}", f"episodes={episodes}", f"resolution={resolution}", f"out_dir={out}"])
    return json.loads((out / "manifest.json").read_text())


def loader_config(resolution: int | None, shuffle_buffer: int = 256) -> ClipConfig:
    """The pretraining clips (causal, H=32, bootstrap clips included), ``clips_per_episode=128`` so that
    each decoded frame (1.5 ms for a 384 px PNG here) serves several clips (the shuffle buffer mixes
    episodes again), frames resized in the workers to ``resolution``."""
    return ClipConfig(horizon=32, convention="causal", actions="previous", clips_per_episode=128,
                      shuffle_buffer=shuffle_buffer, resolution=resolution)


def loader_rate(sources: list[str], batches: int, resolution: int | None, workers: int = 2,
                batch_size: int = 8) -> float:
    """Clips/s of the loader after its first batch (worker start-up excluded)."""
    # full-size 384 px clips are 28 MB each (with their bootstrap clip): a small shuffle buffer there
    config = loader_config(resolution, shuffle_buffer=256 if resolution else 8)
    loader = clip_loader(sources, config, batch_size=batch_size, workers=workers)
    clips, start = 0, None
    for batch in loader:
        if start is None:
            start = time.perf_counter()
            continue
        clips += batch.batch_size[0]
        if clips >= batches * batch_size:
            break
    return clips / (time.perf_counter() - start)


def consumer_rate(sources: list[str], steps: int, run_dir: Path) -> float:
    """Clips/s of the tiny MA-VLCM trainer's step (loss with the EMA bootstrap forward, backward, AdamW) on
    micro-batches of 8 clips fetched beforehand, so that loading is not part of the figure."""
    from omegaconf import OmegaConf

    from marl_vlcm.critics.vlcm.trainer import VlcmTrainer
    from marl_vlcm.jobs.pretrain import PretrainConfig, VlcmDataConfig

    cfg = PretrainConfig(data=VlcmDataConfig(train=sources, clip=loader_config(64), workers=0), micro_batch=8,
                         batch_size=8, run_dir=str(run_dir), stats_clips=64)
    trainer = VlcmTrainer(OmegaConf.to_object(OmegaConf.structured(cfg)))
    stream = trainer.micro_batches(skip=0)
    batches = [next(stream) for _ in range(steps + 1)]
    clips = 0
    for i, batch in enumerate(batches):
        if i == 1:
            start = time.perf_counter()
        loss, _ = trainer.loss(batch)
        trainer.optimizer.zero_grad()
        loss.backward()
        trainer.optimizer.step()
        clips += batch.batch_size[0] if i else 0
    return clips / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20, help="episodes per world (4 per level)")
    parser.add_argument("--batches", type=int, default=150, help="loader batches of 8 clips to time")
    parser.add_argument("--steps", type=int, default=8, help="consumer training steps to time")
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "bench_data")
    parser.add_argument("--reuse", action="store_true", help="reuse datasets collected by an earlier run")
    args = parser.parse_args()
    results: dict = {"episodes": args.episodes, "collection": {}, "loader": {}}
    spectra = {}
    for resolution in RESOLUTIONS:
        dirs = []
        for world in WORLDS:
            out = args.out / f"{world}-{resolution}px"
            manifest = collect(world, resolution, args.episodes, out, args.reuse)
            dirs.append(str(out))
            results["collection"][f"{world}@{resolution}"] = {
                "bytes_per_frame": manifest["bytes_per_frame"], "frames": manifest["frames"],
                "levels": {lv["name"]: {"mean": lv["mean"], "std": lv["std"], "episodes_per_s": lv["episodes_per_s"]}
                           for lv in manifest["levels"]}}
            if resolution == RESOLUTIONS[0]:
                records = [r for p in sorted(out.glob("shard-*.json")) for r in json.loads(p.read_text())["episodes"]]
                spectra[world] = ([lv["name"] for lv in manifest["levels"]], records)
        loader = loader_rate(dirs, args.batches, resolution=64)
        unresized = loader_rate(dirs, args.batches, resolution=None) if resolution != 64 else loader
        consumer = consumer_rate(dirs, args.steps, args.out / "consumer")
        results["loader"][f"{resolution}px"] = {"loader_clips_per_s": loader, "loader_clips_per_s_unresized": unresized,
                                                "consumer_clips_per_s": consumer, "ratio": loader / consumer}
        print(f"{resolution}px frames: loader {loader:.1f} clips/s (2 workers, resized to the tiny backbone's 64 px; "
              f"{unresized:.1f} clips/s at {resolution} px), tiny MA-VLCM trainer {consumer:.1f} clips/s, "
              f"ratio {loader / consumer:.1f}x")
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
