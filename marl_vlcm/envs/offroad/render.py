"""BEV rasteriser: the traversability map in grey, each robot's trail, robot blobs and goal rings.

Pure numpy and fast: the background is built once per terrain and resolution, trails are drawn
incrementally into a persistent layer, and every marker is a precomputed pixel stamp, so the frames
of all worlds of a batch are one copy plus a few fancy-index writes.
"""

from __future__ import annotations

import functools

import numpy as np

from marl_vlcm.envs.offroad.terrain import Terrain

COLOUR_NAMES = ("red", "green", "blue", "orange", "purple", "cyan", "yellow", "magenta")
COLOURS = np.array([(230, 25, 25), (20, 170, 40), (30, 90, 230), (255, 140, 0), (150, 40, 200),
                    (0, 200, 210), (240, 220, 0), (240, 50, 200)], np.uint8)
TRAIL_SHADE = 0.7  # trails are a darker shade of their robot's colour
OUTLINE = np.array((0, 0, 0), np.uint8)
HEADING_TICK = np.array((255, 255, 255), np.uint8)


def _clamp(x: np.ndarray, high: int) -> np.ndarray:
    """``x`` clamped to ``[0, high]`` in place (ufuncs: ``np.clip``'s per-call overhead was a quarter of
    the rendering time)."""
    return np.minimum(np.maximum(x, 0, out=x), high, out=x)


def agent_colours(n_agents: int) -> np.ndarray:
    """``(n, 3)`` uint8 colours of the robots (cycling beyond eight)."""
    return COLOURS[np.arange(n_agents) % len(COLOURS)]


def _stamp(outer: float, inner: float = -1.0) -> tuple[np.ndarray, np.ndarray]:
    """Pixel offsets ``(dr, dc)`` of the annulus ``inner < r <= outer`` (a disc for ``inner < 0``)."""
    span = int(np.ceil(outer))
    dr, dc = np.mgrid[-span:span + 1, -span:span + 1]
    radius = np.hypot(dr, dc)
    keep = (radius <= outer + 0.25) & (radius > inner)
    return dr[keep], dc[keep]


@functools.lru_cache(maxsize=32)
def background(terrain: Terrain, resolution: int) -> np.ndarray:
    """``(R, R, 3)`` grey traversability (black = untraversable), north (+y) up; cached, read-only."""
    idx = np.arange(resolution) * terrain.size // resolution
    trav = terrain.traversability[idx][:, idx][::-1]
    grey = np.where(trav > 0, 60 + 195 * trav, 0).astype(np.uint8)
    image = np.repeat(grey[..., None], 3, -1)
    image.flags.writeable = False
    return image


class BevRenderer:
    """Draws the frames of ``n_worlds`` worlds on one terrain, all in the same numpy calls (a batched
    TorchRL env renders every world of a step at once); call :meth:`reset` at each episode start."""

    def __init__(self, terrain: Terrain, resolution: int, n_agents: int, n_worlds: int = 1) -> None:
        self.resolution = resolution
        self.n_agents = n_agents
        self.scale = resolution / (terrain.size * terrain.cell_size)  # pixels per metre
        self.background = background(terrain, resolution)
        self.colours = agent_colours(n_agents)
        self.trail_colours = (self.colours * TRAIL_SHADE).astype(np.uint8)
        blob = max(2.0, resolution / 48)
        self._robot = _stamp(blob)
        self._outline = _stamp(blob + 1.0)
        self._goal_ring = _stamp(blob + 1.5, blob)
        arm = int(blob + 1.5)
        self._goal_cross = (np.r_[np.arange(-arm, arm + 1), np.zeros(2 * arm + 1, int)],
                            np.r_[np.zeros(2 * arm + 1, int), np.arange(-arm, arm + 1)])
        self._trail = _stamp(max(0.0, resolution / 256 - 0.5))
        self._tick = np.arange(1, int(blob) + 1)
        self.layer = np.repeat(self.background[None], n_worlds, 0)  # (W, R, R, 3): background and trails
        self.drawn = np.zeros(n_worlds, np.int64)  # trail points drawn per world

    def reset(self, worlds: np.ndarray | None = None) -> None:
        """Clear the trails of the selected worlds (a boolean mask or indices; all by default)."""
        worlds = slice(None) if worlds is None else worlds
        self.layer[worlds] = self.background
        self.drawn[worlds] = 0

    def _pixels(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Integer ``(row, col)`` pixels of metric ``(..., 2)`` positions (row 0 is the north edge)."""
        col = np.floor(positions[..., 0] * self.scale).astype(np.int64)
        row = self.resolution - 1 - np.floor(positions[..., 1] * self.scale).astype(np.int64)
        return row, col

    def _paint(self, images: np.ndarray, world: np.ndarray, row: np.ndarray, col: np.ndarray,
               stamp: tuple[np.ndarray, np.ndarray], colours: np.ndarray) -> None:
        """Stamp centres ``row``/``col`` (any shape) of the worlds ``world`` (broadcastable to it) with
        ``colours`` (broadcastable to it plus ``(3,)``); within a world, later centres land on top."""
        rows = _clamp(row[..., None] + stamp[0], self.resolution - 1)
        cols = _clamp(col[..., None] + stamp[1], self.resolution - 1)
        images[np.asarray(world)[..., None], rows, cols] = np.broadcast_to(colours[..., None, :], rows.shape + (3,))

    def draw_trails(self, trails: np.ndarray, t: np.ndarray) -> None:
        """Add the trail segments not drawn yet; ``trails`` is ``(T, W, n, 2)``, world ``w`` holding
        ``t[w] + 1`` positions since its start. Each segment is sampled densely enough to leave no gap
        (one sample per pixel of its longest robot move)."""
        start = np.maximum(self.drawn - 1, 0)
        count = np.maximum(t - start, 0)  # segments not drawn yet, per world
        if not count.any():
            return
        world = np.repeat(np.arange(len(t)), count)  # (M,) the world and index of each new segment
        segment = start[world] + np.arange(len(world)) - np.repeat(np.cumsum(count) - count, count)
        a, b = trails[segment, world], trails[segment + 1, world]  # (M, n, 2) segment ends
        steps = np.ceil(np.abs(b - a).max((1, 2)) * self.scale).astype(np.int64) + 1  # (M,)
        sample = np.arange(steps.max() + 1)
        keep = sample <= steps[:, None]  # (M, S): samples past a segment's end are left out
        u = sample * (1.0 / steps[:, None])  # as np.linspace(0, 1, steps + 1) computes it,
        u[np.arange(len(steps)), steps] = 1.0  # with its exact end point
        row, col = self._pixels(a[:, None] + (b - a)[:, None] * u[..., None, None])  # (M, S, n)
        self._paint(self.layer, np.broadcast_to(world[:, None, None], row.shape)[keep], row[keep], col[keep],
                    self._trail, self.trail_colours)
        self.drawn[count > 0] = t[count > 0] + 1

    def frames(self, positions: np.ndarray, headings: np.ndarray, goals: np.ndarray,
               reached: np.ndarray) -> np.ndarray:
        """Compose ``(W, R, R, 3)`` uint8 frames over the trail layers from ``(W, n, ...)`` states.

        Goals are rings in the robot's colour, crossed until reached; robots are outlined discs
        with a white tick along their heading.
        """
        images = self.layer.copy()
        world = np.arange(len(images))[:, None]  # (W, 1)
        g_row, g_col = self._pixels(goals)
        self._paint(images, world, g_row, g_col, self._goal_ring, self.colours)
        open_world, open_agent = np.nonzero(~reached)
        self._paint(images, open_world, g_row[open_world, open_agent], g_col[open_world, open_agent],
                    self._goal_cross, self.colours[open_agent])
        row, col = self._pixels(positions)
        self._paint(images, world, row, col, self._outline, OUTLINE)
        self._paint(images, world, row, col, self._robot, self.colours)
        t_row = _clamp(row[..., None] - np.round(np.sin(headings)[..., None] * self._tick).astype(np.int64),
                       self.resolution - 1)
        t_col = _clamp(col[..., None] + np.round(np.cos(headings)[..., None] * self._tick).astype(np.int64),
                       self.resolution - 1)
        images[world[..., None], t_row, t_col] = HEADING_TICK
        return images
