"""Numpy rasterizer of the semantic bird's-eye view of RWARE (the paper's Fig. 2(b) style).

Cells are drawn as flat colours (floor, shelf slot, goal, shelf, requested shelf) and upscaled with one
precomputed gather; agents are stamped as per-index coloured disks with a black heading dot and a
white centre square while they carry a shelf.
"""

from __future__ import annotations

import numpy as np
from rware.warehouse import _LAYER_SHELFS, Warehouse

PAD = (40, 40, 40)
GRID_LINE = (170, 170, 170)
CORRIDOR = (236, 236, 236)
SLOT = (206, 206, 206)  # empty shelf slot
GOAL = (95, 95, 95)
SHELF = (150, 110, 60)
REQUESTED = (0, 176, 80)
HEADING = (0, 0, 0)
LOADED = (255, 255, 255)
AGENT_COLOURS = np.array([(220, 30, 30), (30, 90, 230), (255, 150, 0), (230, 0, 230), (0, 200, 220),
                          (240, 220, 0), (130, 60, 220), (255, 130, 180), (0, 0, 120), (120, 0, 40)], np.uint8)
# Unit heading vectors (dx, dy) of rware's Direction values UP, DOWN, LEFT, RIGHT.
_HEADINGS = ((0, -1), (0, 1), (-1, 0), (1, 0))


def agent_colour(index: int) -> np.ndarray:
    """Colour of agent ``index`` (the palette repeats after ten agents)."""
    return AGENT_COLOURS[index % len(AGENT_COLOURS)]


def _sprites(cell: int) -> tuple[np.ndarray, list[np.ndarray], np.ndarray]:
    """Boolean ``(cell, cell)`` masks: body disk, heading dot per direction, loaded square."""
    centre = (cell - 1) / 2.0
    ys, xs = np.mgrid[0:cell, 0:cell].astype(np.float32) - centre
    body = xs ** 2 + ys ** 2 <= (0.42 * cell) ** 2
    dot_r, offset = max(0.13 * cell, 0.5), 0.27 * cell
    heading = [(xs - dx * offset) ** 2 + (ys - dy * offset) ** 2 <= dot_r ** 2 for dx, dy in _HEADINGS]
    loaded = (np.abs(xs) <= 0.14 * cell) & (np.abs(ys) <= 0.14 * cell)
    return body, heading, loaded & ~np.any(heading, axis=0)


class BevRenderer:
    """Renders one warehouse layout at one resolution; all index arrays are built once here.

    Args:
        grid_shape: ``(height, width)`` in cells.
        goals: goal cells as ``(x, y)``.
        highways: ``(height, width)`` 1 on corridor cells, 0 on shelf slots (rware's ``highways``).
        resolution: side of the square frame in pixels.
    """

    def __init__(self, grid_shape: tuple[int, int], goals: list[tuple[int, int]], highways: np.ndarray,
                 resolution: int) -> None:
        height, width = grid_shape
        self.width, self.cell = width, resolution // max(height, width)
        self.origin = ((resolution - self.cell * width) // 2, (resolution - self.cell * height) // 2)
        n_cells = height * width
        # Colour table: one entry per cell, then the padding and the grid line colours.
        self.base = np.empty((n_cells + 2, 3), np.uint8)
        self.base[:n_cells] = np.where(highways.reshape(-1, 1) > 0, CORRIDOR, SLOT)
        for x, y in goals:
            self.base[y * width + x] = GOAL
        self.base[n_cells], self.base[n_cells + 1] = PAD, GRID_LINE
        self.index = self._index_map(resolution, height, width, n_cells)
        self.body, self.heading, self.loaded = _sprites(self.cell)

    def _index_map(self, resolution: int, height: int, width: int, n_cells: int) -> np.ndarray:
        """``(R, R)`` entry of the colour table for every pixel."""
        def axis(origin: int, n: int) -> tuple[np.ndarray, np.ndarray]:
            offset = np.arange(resolution) - origin
            cell = offset // self.cell
            inside = (offset >= 0) & (cell < n)
            line = inside & (offset % self.cell == 0) if self.cell >= 6 else np.zeros(resolution, bool)
            return np.where(inside, cell, -1), line

        cols, col_line = axis(self.origin[0], width)
        rows, row_line = axis(self.origin[1], height)
        index = rows[:, None] * width + cols[None, :]
        index[(rows[:, None] < 0) | (cols[None, :] < 0)] = n_cells
        index[row_line[:, None] | col_line[None, :]] = n_cells + 1
        return index

    def render(self, warehouse: Warehouse) -> np.ndarray:
        """``(R, R, 3)`` uint8 frame of a reset ``rware.warehouse.Warehouse``."""
        table = self.base.copy()
        shelves = warehouse.grid[_LAYER_SHELFS].reshape(-1) > 0
        table[:-2][shelves] = SHELF
        for shelf in warehouse.request_queue:
            table[shelf.y * self.width + shelf.x] = REQUESTED
        frame = np.take(table, self.index, axis=0)
        c = self.cell
        for i, agent in enumerate(warehouse.agents):
            x0, y0 = self.origin[0] + agent.x * c, self.origin[1] + agent.y * c
            patch = frame[y0:y0 + c, x0:x0 + c]
            patch[self.body] = agent_colour(i)
            patch[self.heading[agent.dir.value]] = HEADING
            if agent.carrying_shelf is not None:
                patch[self.loaded] = LOADED
        return frame
