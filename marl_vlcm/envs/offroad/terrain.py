"""Seeded fractal terrain: a 2.5D height map and the traversability map derived from its slopes.

As in the paper, traversability comes from local height gradients checked against the robot's roll
and pitch limits and the friction cone (``atan(0.7)`` ~ 35 degrees). The map is heading-agnostic,
so a cell is only as steep as the strictest of the three limits allows.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

OCTAVES = 5
PERSISTENCE = 0.55
SHARPNESS = 3.0  # exponent on the [0, 1] fractal: flat valleys, steep hills, as on real offroad maps
# The fractal is scaled so that this share of cells is steeper than STEEP_SLOPE_DEG: every seed then
# gives a comparable amount of obstacles, while the robot limits still decide which cells are blocked.
STEEP_FRACTION = 0.1
STEEP_SLOPE_DEG = 25.0
SAFE_MIN_TRAVERSABILITY = 0.3  # starts and goals lie on ground at least this traversable


def _upsample(grid: np.ndarray, size: int) -> np.ndarray:
    """Bilinear interpolation of a coarse ``(k, k)`` lattice onto ``(size, size)`` cell centres."""
    k = grid.shape[0]
    coords = np.linspace(0.0, k - 1.0, size)
    rows = np.stack([np.interp(coords, np.arange(k), row) for row in grid])
    return np.stack([np.interp(coords, np.arange(k), col) for col in rows.T], axis=1)


def fractal_heights(size: int, seed: int) -> np.ndarray:
    """Sum of octaves of interpolated value noise in ``[0, 1]``, sharpened; ``(size, size)``."""
    rng = np.random.default_rng(seed)
    heights = np.zeros((size, size))
    for octave in range(OCTAVES):
        lattice = rng.random((2 ** (octave + 1) + 1,) * 2)
        heights += PERSISTENCE ** octave * _upsample(lattice, size)
    heights -= heights.min()
    return (heights / max(heights.max(), 1e-9)) ** SHARPNESS


def slope_traversability(heights_m: np.ndarray, cell_size: float, roll_limit_deg: float,
                         pitch_limit_deg: float, friction: float) -> np.ndarray:
    """Traversability in ``[0, 1]``: ``1 - slope / limit``, zero where the slope exceeds the limit.

    ``limit`` is the smallest of the roll limit, the pitch limit and the friction angle ``atan(friction)``.
    """
    gy, gx = np.gradient(heights_m, cell_size)
    slope = np.arctan(np.hypot(gx, gy))
    limit = min(np.radians(roll_limit_deg), np.radians(pitch_limit_deg), np.arctan(friction))
    return np.clip(1.0 - slope / limit, 0.0, 1.0)


def _largest_component(mask: np.ndarray) -> np.ndarray:
    labels, count = ndimage.label(mask)
    if count == 0:
        return mask
    sizes = np.bincount(labels.ravel())[1:]
    return labels == 1 + int(np.argmax(sizes))


@dataclass(frozen=True, eq=False)
class Terrain:
    """One terrain; arrays are indexed ``[row, col]`` = ``[y cell, x cell]``.

    Attributes:
        heights: height map in metres.
        traversability: ``[0, 1]``; zero outside the largest connected traversable region.
        passable: cells a robot may occupy (``traversability > 0``), one connected region.
        safe: passable cells whose 8 neighbours are passable too and whose traversability is at least
            ``SAFE_MIN_TRAVERSABILITY``, again one connected region: where starts and goals are drawn.
        cell_size: metres per cell.

    Compared and hashed by identity: terrains are cached, so equal configs share one object.
    """

    heights: np.ndarray
    traversability: np.ndarray
    passable: np.ndarray
    safe: np.ndarray
    cell_size: float

    @property
    def size(self) -> int:
        return self.traversability.shape[0]

    def cells(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(row, col, inside)`` integer cells of ``(..., 2)`` metric ``(x, y)`` positions.

        Cells are clipped into the map; ``inside`` says whether the position lies on the map.
        """
        idx = np.floor(positions / self.cell_size).astype(np.int64)
        inside = ((idx >= 0) & (idx < self.size)).all(-1)
        idx = np.clip(idx, 0, self.size - 1)
        return idx[..., 1], idx[..., 0], inside


@functools.lru_cache(maxsize=16)
def make_terrain(seed: int, size: int, cell_size: float, roll_limit_deg: float, pitch_limit_deg: float,
                 friction: float) -> Terrain:
    """Build (and cache) the terrain of ``seed``; arrays are read-only because they are shared."""
    heights = fractal_heights(size, seed)
    gy, gx = np.gradient(heights, cell_size)
    heights = heights * np.tan(np.radians(STEEP_SLOPE_DEG)) / np.quantile(np.hypot(gx, gy), 1 - STEEP_FRACTION)
    trav = slope_traversability(heights, cell_size, roll_limit_deg, pitch_limit_deg, friction)
    passable = _largest_component(trav > 0)
    trav = np.where(passable, trav, 0.0)
    eroded = ndimage.binary_erosion(passable, structure=np.ones((3, 3), bool), border_value=0)
    safe = _largest_component(eroded & (trav >= SAFE_MIN_TRAVERSABILITY))
    for array in (heights, trav, passable, safe):
        array.flags.writeable = False
    return Terrain(heights, trav, passable, safe, cell_size)
