"""Training checkpoints (``marl-vlcm train``'s ``checkpoint.pt``, ``pretrain``'s ``trainer_state.pt``) that load
without executing code (``torch.load(weights_only=True)``), written atomically; a full disk raises an
``OSError(ENOSPC)`` naming the checkpoint, and non-finite tensors can be found before a checkpoint is trusted.
A pretrained critic's checkpoint folder (config.json + safetensors) is :mod:`marl_vlcm.critics.checkpoint`'s."""

from __future__ import annotations

import dataclasses
import io
import os
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

import torch

from marl_vlcm.io import atomic_path


def save_checkpoint(path: str | os.PathLike, payload: dict[str, Any]) -> None:
    """Write ``payload`` (tensors, state dicts, plain Python values) to ``path`` atomically."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        # serialised in memory, written from Python: a failed write raises OSError (ENOSPC, ...), where
        # torch's C++ writer reports "basic_ios::clear: iostream error" or "unexpected pos"
        buffer = io.BytesIO()
        torch.save(payload, buffer)
        with open(tmp, "wb") as handle:
            handle.write(buffer.getbuffer())
            handle.flush()
            os.fsync(handle.fileno())


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint`; no pickled code is executed."""
    path = Path(path)
    if path.is_dir():
        raise FileNotFoundError(f"{path} is a directory, not a checkpoint file (a marl-vlcm train run's is "
                                "<run_dir>/checkpoint.pt)")
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # unpickling and zip errors name no file
        raise ValueError(f"{path} is not a readable checkpoint ({type(exc).__name__}: {exc}): the file is damaged, "
                         "truncated or not written by marl-vlcm") from exc


def _tensors(value: Any, prefix: str) -> Iterator[tuple[str, torch.Tensor]]:
    if isinstance(value, torch.Tensor):
        yield prefix, value
    elif isinstance(value, Mapping):
        for key, item in value.items():
            yield from _tensors(item, f"{prefix}.{key}" if prefix else str(key))
    elif isinstance(value, (list, tuple)):
        for i, item in enumerate(value):
            yield from _tensors(item, f"{prefix}.{i}" if prefix else str(i))


def non_finite_tensors(state: Any, prefix: str = "") -> list[str]:
    """Names (dotted paths) of the floating-point tensors in ``state`` holding a NaN or an infinity."""
    return [name for name, t in _tensors(state, prefix)
            if t.is_floating_point() and t.numel() and not bool(torch.isfinite(t).all())]


def flatten(config: Any, prefix: str = "") -> dict[str, Any]:
    """``{"a.b": value}`` of a nested dict (a resolved config)."""
    if not isinstance(config, dict):
        return {prefix: config}
    out: dict[str, Any] = {}
    for key, value in config.items():
        out.update(flatten(value, f"{prefix}.{key}" if prefix else str(key)))
    return out


def config_differences(saved: dict[str, Any], new: dict[str, Any], may_change: tuple[str, ...],
                       defaults: dict[str, Any] | None = None) -> list[str]:
    """``key: saved -> new`` for every leaf that differs, except those under ``may_change`` and those the
    saved config lacks (a field added since) whose new value is the field's default in ``defaults``."""
    a, b = flatten(saved), flatten(new)
    d = flatten(defaults or {})
    free = lambda key: any(key == p or key.startswith(p + ".") for p in may_change)  # noqa: E731
    added = lambda key: key not in a and key in d and b.get(key) == d[key]  # noqa: E731
    return [f"{key}: {a.get(key, '<absent>')!r} -> {b.get(key, '<absent>')!r}"
            for key in sorted(set(a) | set(b))
            if not free(key) and not added(key) and a.get(key, "<absent>") != b.get(key, "<absent>")]


def default_values(config: Any) -> dict[str, Any]:
    """``asdict(config)`` with every value replaced by its field's default, nested dataclasses of the
    types ``config`` holds included (``{}`` where a type has no default for a field)."""
    try:
        fresh = type(config)()
    except TypeError:
        return {}
    out: dict[str, Any] = {}
    for field in dataclasses.fields(config):
        value = getattr(config, field.name)
        out[field.name] = default_values(value) if dataclasses.is_dataclass(value) else \
            dataclasses.asdict(fresh)[field.name]
    return out


def wrapped_layout_keys(state: dict[str, Any], expected: Iterable[str]) -> dict[str, Any]:
    """``state`` (a learner state dict) with its keys in the layout of ``expected``.

    bf16 train checkpoints of marl-vlcm 0.1.0 wrapped the critic (``critic.critic.*``) and the actor's
    network (an extra ``module.`` segment) in autocast modules. Each such key maps to the one key of
    ``expected`` that drops the wrapper; keys already in ``expected`` stay. A key that maps to none is left
    as it is, for ``load_state_dict`` to report."""
    expected = set(expected)
    renamed = {}
    for key, value in state.items():
        if key not in expected:
            parts = key.split(".")
            candidates = [".".join(parts[:i] + parts[i + 1:]) for i, part in enumerate(parts)
                          if part in ("critic", "module") and i + 1 < len(parts)]
            key = next((c for c in candidates if c in expected), key)
        renamed[key] = value
    return renamed
