"""Which floating-point precision a job runs its networks in, and whether bf16 pays on this machine.

Every job runs in fp32 unless asked: fp32 gives the same figures on every CPU, while bf16 kernels round
differently on CPUs with and without native bf16. bf16 autocast is faster than fp32 only where the hardware
runs bf16 matmuls natively: a GPU with bf16, or a CPU with AVX512-BF16 or AMX. Elsewhere torch emulates bf16
and MAPPO runs several times slower than in fp32. The opt-in ``precision=auto`` therefore picks bf16 only
where it is native; ``precision=bf16`` is honoured everywhere, with one warning that states the measured
slowdown where it is emulated.

The decision reads the kernels torch reports (``torch.backends.cpu.get_cpu_capability()`` and the
AVX512-BF16/AMX flags). Where those do not settle it (an AVX-512 CPU without the flags exposed, an ARM CPU),
a matmul probe of about one second times bf16 against fp32 and decides.
"""

from __future__ import annotations

import functools
import logging
import time
from dataclasses import dataclass

import torch

log = logging.getLogger(__name__)

PRECISIONS = ("auto", "fp32", "bf16")
# CPU capabilities under which torch has no bf16 matmul kernels: bf16 is certainly emulated there
_EMULATING_CAPABILITIES = ("DEFAULT", "NO AVX", "AVX", "AVX2")


@dataclass(frozen=True)
class Bf16Support:
    """Whether bf16 is native on a device, how that was decided, and the probe's bf16/fp32 time ratio."""

    native: bool
    reason: str
    ratio: float | None = None  # bf16 time / fp32 time of the matmul probe, where it ran


def probe_bf16_ratio(seconds: float = 1.0, size: int = 256) -> float:
    """Time a ``size``-wide linear layer's forward and backward on ``4 * size`` rows on the CPU, under bf16
    autocast and in fp32 (what ``precision=bf16`` does to the networks), about ``seconds`` in all, and return
    the ratio of their mean times (bf16 / fp32; above 1 means bf16 is slower here)."""
    layer = torch.nn.Linear(size, size)
    x = torch.randn(4 * size, size, requires_grad=True)

    def step(bf16: bool) -> None:
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            y = layer(x)
        y.float().sum().backward()

    def mean_time(bf16: bool, budget: float) -> float:
        n, start = 0, time.perf_counter()
        while n == 0 or time.perf_counter() - start < budget:
            step(bf16)
            n += 1
        return (time.perf_counter() - start) / n

    for bf16 in (False, True, False, True):  # warm-up: thread pool, allocator and kernels of both
        step(bf16)
    return mean_time(True, seconds / 2) / mean_time(False, seconds / 2)


def _cpu_flags() -> tuple[bool | None, bool | None]:
    """(AVX512-BF16, AMX tiles) as torch's CPU feature checks report them; ``None`` where torch lacks one."""
    cpu = getattr(torch, "cpu", None)
    bf16 = getattr(cpu, "_is_avx512_bf16_supported", None)
    amx = getattr(cpu, "_is_amx_tile_supported", None)
    return (bf16() if bf16 else None), (amx() if amx else None)


@functools.cache
def cpu_bf16_support() -> Bf16Support:
    """Whether this CPU runs bf16 natively: from torch's reported kernels, else from the matmul probe."""
    capability = torch.backends.cpu.get_cpu_capability()
    avx512_bf16, amx = _cpu_flags()
    if avx512_bf16 or amx:
        names = [name for name, on in (("AVX512-BF16", avx512_bf16), ("AMX", amx)) if on]
        return Bf16Support(True, f"CPU capability {capability} with {'/'.join(names)}")
    if capability in _EMULATING_CAPABILITIES:
        return Bf16Support(False, f"CPU capability {capability}, no AVX512-BF16 or AMX")
    ratio = probe_bf16_ratio()
    return Bf16Support(ratio < 1.0, f"CPU capability {capability}, decided by a matmul probe", ratio)


def bf16_support(device: str) -> Bf16Support:
    """Whether ``device`` (``cpu``, ``cuda``, ``cuda:N``) runs bf16 natively."""
    if torch.device(device).type == "cuda":
        native = torch.cuda.is_bf16_supported()
        return Bf16Support(native, "CUDA device " + ("with" if native else "without") + " bf16")
    return cpu_bf16_support()


def check_precision(precision: str, key: str = "precision") -> None:
    """A ``ValueError`` naming ``key`` and the valid choices when ``precision`` is not one of them."""
    if precision not in PRECISIONS:
        raise ValueError(f"{key}={precision!r} is invalid; valid: {', '.join(PRECISIONS)}")


@functools.cache
def _warn_emulated(key: str, device: str, reason: str, ratio: float | None) -> None:
    """Log the emulated-bf16 warning once per (key, device) in a process, with the probe's measured ratio
    (the probe runs here if the decision did not need it)."""
    if ratio is None and torch.device(device).type == "cpu":
        ratio = probe_bf16_ratio()
    measured = f"a linear-layer probe ran bf16 at {ratio:.1f}x the fp32 time" if ratio is not None else \
        "bf16 matmuls are emulated"
    log.warning("%s=bf16 on device=%s: this machine has no native bf16 (%s); %s, so training will be slower "
                "than in fp32. Running in bf16 as asked; %s=auto or fp32 is faster here.",
                key, device, reason, measured, key)


def resolve_precision(precision: str, device: str, key: str = "precision") -> str:
    """``fp32`` or ``bf16``: what the job runs in.

    ``auto`` is bf16 where ``device`` runs it natively and fp32 elsewhere; ``bf16`` stays bf16 and logs one
    warning with the measured slowdown where it would be emulated; ``fp32`` stays fp32.
    """
    check_precision(precision, key)
    if precision == "fp32":
        return "fp32"
    support = bf16_support(device)
    if precision == "auto":
        return "bf16" if support.native else "fp32"
    if not support.native:
        _warn_emulated(key, device, support.reason, support.ratio)
    return "bf16"
