"""The real LLaVA-OneVision-0.5B architecture as the MA-VLCM backbone: training s/iteration and inference s/clip.

The backbone is built from its published config in code (``reference_backbone``: random weights, no download)
and runs H=32 frames at 384 px (196 visual tokens per frame plus ``<OBS>_t``: 6,304 tokens and the prompt per
clip), bf16 weights and SDPA on a GPU, in both modes: ``frozen`` (graph, projection and heads train) and
``lora`` (plus r=16 adapters in the vision tower and the LM). One training iteration = forward, backward and
AdamW step on a micro-batch of ``--batch`` clips (the trainer accumulates these to its effective batch of 32);
inference = a no-grad forward of the same clips, per clip. The paper reports 0.20 (frozen) and 0.23 (LoRA)
s/iteration on an H200. Synthetic clips of ``offroad-3ag``: timing does not depend on the values.

Run on a GPU: ``python benchmarks/bench_vlcm_gpu.py [--batch 1] [--iterations 10]`` (writes
``benchmarks/results/vlcm_gpu.json``); a CPU smoke run: ``--device cpu --dtype fp32 --layers 1 --horizon 2``.
"""

from __future__ import annotations

import argparse
import time

import torch
from tensordict import NonTensorStack, TensorDict

from marl_vlcm.critics.vlcm.backbones import reference_backbone
from marl_vlcm.critics.vlcm.model import VisionLanguageCritic, VlcmModelConfig, trainable_parameters

from common import write_results

WORLD, AGENTS, OBS_DIM, ACTION_DIM = "offroad-3ag", 3, 46, 2


def synthetic_clips(batch: int, horizon: int, resolution: int, prompt: str, device: torch.device) -> TensorDict:
    """``batch`` fully valid clips of ``horizon`` steps with random frames and states."""
    g = torch.Generator().manual_seed(0)
    shape = (batch, horizon)
    clips = TensorDict({
        "obs": torch.randn(*shape, AGENTS, OBS_DIM, generator=g),
        "actions": torch.rand(*shape, AGENTS, ACTION_DIM, generator=g) * 2 - 1,
        "adjacency": torch.ones(*shape, AGENTS, AGENTS),
        "valid": torch.ones(*shape, dtype=torch.bool),
        "time_left": torch.arange(horizon, 0, -1).float().expand(*shape),
        "frames": torch.randint(0, 256, (*shape, 3, resolution, resolution), generator=g, dtype=torch.uint8),
        "agent_mask": torch.ones(batch, AGENTS, dtype=torch.bool),
        "obs_mask": torch.ones(batch, AGENTS, OBS_DIM, dtype=torch.bool),
        "action_mask": torch.ones(batch, ACTION_DIM, dtype=torch.bool)}, batch_size=[batch]).to(device)
    clips["prompt"] = NonTensorStack.from_list([prompt] * batch)
    clips["world"] = NonTensorStack.from_list([WORLD] * batch)
    return clips


def timed(fn, device: torch.device, repeats: int) -> float:
    """Mean seconds of ``fn()`` over ``repeats`` calls after one warm-up call."""
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    fn()
    sync()
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    sync()
    return (time.perf_counter() - start) / repeats


def measure(mode: str, args: argparse.Namespace, clips: TensorDict, device: torch.device) -> dict:
    dtype = torch.bfloat16 if args.dtype == "bf16" else torch.float32
    torch.manual_seed(0)
    backbone = reference_backbone(args.backbone, dtype=dtype, device=device, layers=args.layers)
    cfg = VlcmModelConfig(backbone=args.backbone, mode=mode, dtype=args.dtype,
                          gradient_checkpointing=args.gradient_checkpointing)
    model = VisionLanguageCritic(cfg, backbone=backbone).to(device)
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=3e-4)
    target = torch.zeros(clips.batch_size[0], args.horizon, device=device)

    def train_step() -> None:
        out = model(clips)
        loss = (out["raw_value"] - target).pow(2).mean()
        loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)

    @torch.no_grad()
    def infer() -> None:
        model(clips)

    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    model.train()
    train_s = timed(train_step, device, args.iterations)
    model.eval()
    infer_s = timed(infer, device, args.iterations)
    tokens = model.sequence(clips[:1], model.frame_tokens(clips["frames"][:1]))[0].shape[1]
    result = {"train_s_per_iteration": train_s, "inference_s_per_clip": infer_s / clips.batch_size[0],
              "tokens_per_clip": tokens, "trainable_parameters": trainable_parameters(model),
              "backbone_parameters": sum(p.numel() for p in backbone.parameters())}
    if device.type == "cuda":
        result["peak_memory_gib"] = torch.cuda.max_memory_allocated(device) / 2**30
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backbone", default="llava-onevision-0.5b")
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--dtype", default="bf16", choices=["bf16", "fp32"])
    parser.add_argument("--batch", type=int, default=1, help="clips per micro-batch")
    parser.add_argument("--horizon", type=int, default=32)
    parser.add_argument("--iterations", type=int, default=10)
    parser.add_argument("--layers", type=int, default=None, help="fewer layers per tower (smoke runs only)")
    parser.add_argument("--gradient-checkpointing", action="store_true")
    parser.add_argument("--modes", nargs="+", default=["frozen", "lora"], choices=["frozen", "lora"])
    parser.add_argument("--out", default="vlcm_gpu", help="results file name (benchmarks/results/<out>.json)")
    args = parser.parse_args()
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: no CUDA device here (a CPU smoke run: --device cpu --dtype fp32 --layers 1)")
    from marl_vlcm.envs import make

    env = make(WORLD)
    env.reset(seed=0)
    clips = synthetic_clips(args.batch, args.horizon, 384, env.prompt, device)
    results = {"backbone": args.backbone, "device": torch.cuda.get_device_name(device) if device.type == "cuda"
               else "cpu", "dtype": args.dtype, "batch": args.batch, "horizon": args.horizon, "resolution": 384,
               "layers": args.layers or "all", "gradient_checkpointing": args.gradient_checkpointing, "modes": {}}
    for mode in args.modes:
        results["modes"][mode] = m = measure(mode, args, clips, device)
        print(f"{args.backbone} {mode}: training {m['train_s_per_iteration']:.3f} s/iteration ({args.batch} clip(s)), "
              f"inference {m['inference_s_per_clip']:.3f} s/clip, {m['tokens_per_clip']} tokens per clip, "
              f"trainable {sum(m['trainable_parameters'].values()) / 1e6:.1f}M")
    print(f"wrote {write_results(args.out, results)}")


if __name__ == "__main__":
    main()
