"""Checks of config values that jobs run before any work: each error names the key, the bad value and
what is valid."""

from __future__ import annotations

import math
from typing import Any


def check_seed(key: str, value: Any) -> None:
    """A seed: an int >= 0 (numpy and the envs reject negative seeds, torch would take them)."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ValueError(f"{key}={value!r} is invalid: expected an int >= 0")


def check_positive(key: str, value: Any, kind: str = "number") -> None:
    """A finite number > 0 (learning rates, counts); ``kind`` words the error (``"int"``, ``"learning rate"``)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0 \
            or (kind == "int" and not isinstance(value, int)):
        raise ValueError(f"{key}={value!r} is invalid: expected a positive {kind}")


def check_non_negative(key: str, value: Any) -> None:
    """A finite number >= 0 (coefficients, margins)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
        raise ValueError(f"{key}={value!r} is invalid: expected a number >= 0")


def check_interval(key: str, value: Any, low: float, high: float, *, low_open: bool, high_open: bool) -> None:
    """A number in the interval from ``low`` to ``high`` (open or closed at either end)."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) \
        and (value > low if low_open else value >= low) and (value < high if high_open else value <= high)
    if not ok:
        interval = f"{'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
        raise ValueError(f"{key}={value!r} is invalid: expected a number in {interval}")


def check_multiple(key: str, value: int, unit_key: str, unit: int) -> None:
    """``value`` a positive multiple of ``unit``: a budget that is not one would be cut or rounded without a
    word, so the error names the two nearest valid values instead."""
    if unit <= 0 or value % unit == 0 and value > 0:
        return
    below, above = value // unit * unit, (value // unit + 1) * unit
    nearest = f"{below} or {above}" if below > 0 else f"{above}"
    raise ValueError(f"{key}={value} is invalid: it must be a multiple of {unit_key} = {unit} (nothing is cut or "
                     f"rounded); nearest valid: {nearest}")
