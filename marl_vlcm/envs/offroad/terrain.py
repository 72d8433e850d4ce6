"""Seeded fractal terrain: a 2.5D height map and the traversability map derived from its slopes.

As in the paper, traversability comes from local height gradients checked against the robot's roll
and pitch limits and the friction cone (``atan(0.7)`` ~ 35 degrees). The map is heading-agnostic,
so a cell is only as steep as the strictest of the three limits allows.
"""

from __future__ import annotations

import functools
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
from scipy import ndimage, sparse
from scipy.sparse import csgraph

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


# ---------------------------------------------------------------------------------------------------
# Global planner: weighted Dijkstra on the traversability cost map (one implementation, shared by the
# scripted expert and by the planner hint in every robot's observation).

PLAN_WEIGHT = 4.0  # Dijkstra cost per cell: 1 + PLAN_WEIGHT * rough_weight * (1 - traversability)
EDGE_COST = 20.0  # extra cost of cells next to untraversable ground, to keep a margin
FIELD_CACHE = 4096  # cost-to-go fields kept per planner (LRU over goal cells; a 64 x 64 map has 4096 cells)
# The 8 neighbour offsets (d_row, d_col); the last 4 are each undirected edge once.
STEPS = np.array([(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)])


def edge_cells(passable: np.ndarray) -> np.ndarray:
    """Passable cells with an untraversable (or off-map) 8-neighbour."""
    return passable & ~ndimage.binary_erosion(passable, np.ones((3, 3), bool), border_value=0)


def plan_cost(terrain: Terrain, rough_weight: float) -> np.ndarray:
    """``(S, S)`` planner cost per cell: ``1 + PLAN_WEIGHT * rough_weight * (1 - trav) + EDGE_COST * edge``."""
    return (1.0 + PLAN_WEIGHT * rough_weight * (1.0 - terrain.traversability)
            + EDGE_COST * edge_cells(np.asarray(terrain.passable)))


def grid_graph(cost: np.ndarray, blocked: np.ndarray, cell_size: float) -> sparse.csr_matrix:
    """8-connected graph of the unblocked cells; an edge costs its length times the mean cell cost."""
    size = cost.shape[0]
    index = np.arange(size * size).reshape(size, size)
    rows, cols, weights = [], [], []
    for dr, dc in STEPS[4:]:
        src = index[max(0, -dr):size - max(0, dr), max(0, -dc):size - max(0, dc)]
        dst = src + dr * size + dc
        ok = ~blocked.ravel()[src] & ~blocked.ravel()[dst]
        length = cell_size * np.hypot(dr, dc)
        rows.append(src[ok])
        cols.append(dst[ok])
        weights.append(length * 0.5 * (cost.ravel()[src[ok]] + cost.ravel()[dst[ok]]))
    graph = sparse.csr_matrix((np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))),
                              shape=(size * size, size * size))
    return graph + graph.T


def descent_steps(fields: np.ndarray) -> np.ndarray:
    """``(n, S, S)`` index into ``STEPS`` of each cell's lowest 8-neighbour, or ``len(STEPS)`` where no
    neighbour is lower (the goal, unreachable cells)."""
    size = fields.shape[-1]
    padded = np.pad(fields, ((0, 0), (1, 1), (1, 1)), constant_values=np.inf)
    shifted = np.stack([padded[:, 1 + dr:1 + dr + size, 1 + dc:1 + dc + size] for dr, dc in STEPS], 1)
    best = shifted.argmin(1)
    improves = np.take_along_axis(shifted, best[:, None], 1)[:, 0] < fields
    return np.where(improves, best, len(STEPS))


def descent(fields: np.ndarray) -> np.ndarray:
    """``(n, S, S)`` flat index of each cell's steepest-descent neighbour (itself at a minimum)."""
    size = fields.shape[-1]
    step = descent_steps(fields)
    moves = np.concatenate([STEPS, [(0, 0)]])[step]
    rows, cols = np.indices((size, size))
    return (rows + moves[..., 0]) * size + cols + moves[..., 1]


class CostToGo:
    """Cost-to-go fields of one terrain and cost map, per goal cell, with an LRU cache of ``capacity``.

    ``hints(goal_cells)`` gives, per goal cell, the flat ``(S*S,)`` float32 cost-to-go (``inf`` on blocked
    cells) and the int8 ``(S*S,)`` descent step (an index into ``STEPS``, ``len(STEPS)`` at a minimum).
    """

    def __init__(self, terrain: Terrain, rough_weight: float, capacity: int = FIELD_CACHE) -> None:
        self.size = terrain.size
        self.capacity = capacity
        self.graph = grid_graph(plan_cost(terrain, rough_weight), ~np.asarray(terrain.passable),
                                terrain.cell_size)
        self._cache: OrderedDict[int, tuple[np.ndarray, np.ndarray]] = OrderedDict()

    def fields(self, goal_cells: np.ndarray) -> np.ndarray:
        """``(k, S, S)`` float64 cost-to-go from each flat goal cell (uncached)."""
        return csgraph.dijkstra(self.graph, indices=np.asarray(goal_cells)).reshape(-1, self.size, self.size)

    def hints(self, goal_cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``((k, S*S) float32 cost-to-go, (k, S*S) int8 descent steps)`` of flat goal cells ``(k,)``."""
        goal_cells = [int(c) for c in np.asarray(goal_cells).reshape(-1)]
        missing = sorted({c for c in goal_cells if c not in self._cache})
        if missing:
            fields = self.fields(np.array(missing))
            steps = descent_steps(fields).astype(np.int8)
            for cell, field, step in zip(missing, fields, steps):
                value, step = field.astype(np.float32).ravel(), step.ravel()
                value.flags.writeable = step.flags.writeable = False
                self._cache[cell] = (value, step)
        out = [self._cache[c] for c in goal_cells]
        for cell in goal_cells:
            self._cache.move_to_end(cell)
        while len(self._cache) > self.capacity:
            self._cache.popitem(last=False)
        return np.stack([o[0] for o in out]), np.stack([o[1] for o in out])


@functools.lru_cache(maxsize=16)
def cost_to_go(terrain: Terrain, rough_weight: float) -> CostToGo:
    """The (cached, shared) planner of a terrain under a traversability weight."""
    return CostToGo(terrain, rough_weight)
