"""Waypoint planning on a maze grid and the PD controller that follows the waypoints.

The maze map is the gymnasium-robotics list of rows (``1`` = wall, anything else = free).
Cell ``(i, j)`` (row, column) has its centre at

    x = (j + 0.5) * s - x_center        y = y_center - (i + 0.5) * s

with ``s`` the maze scaling, ``x_center = n_cols * s / 2`` and ``y_center = n_rows * s / 2``,
exactly as ``gymnasium_robotics.envs.maze.maze_v4.Maze.cell_rowcol_to_xy`` computes it.

For every possible target cell a breadth-first search from the target gives each free cell its
next cell on a shortest 4-connected path, so following the plan costs one table look-up a step.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

#: Proportional gain of the controller: action = KP * (waypoint - position) - KD * velocity.
KP = 10.0
#: Derivative (velocity damping) gain of the controller.
KD = 1.0

_NEIGHBOURS = ((-1, 0), (1, 0), (0, -1), (0, 1))


@dataclass(frozen=True)
class MazeGrid:
    """Free cells of a maze map and the conversion between cells and world coordinates.

    Attributes:
        free: (n_rows, n_cols) bool, True where the cell is not a wall.
        cells: the free cells as (row, col), in row-major order; a cell's index is its target id.
        scaling: side length of one cell in world units.
    """

    free: np.ndarray  # (n_rows, n_cols) bool
    cells: tuple[tuple[int, int], ...]
    scaling: float = 1.0

    @property
    def x_center(self) -> float:
        return self.free.shape[1] * self.scaling / 2

    @property
    def y_center(self) -> float:
        return self.free.shape[0] * self.scaling / 2

    def cell_xy(self, cell: tuple[int, int]) -> tuple[float, float]:
        """World coordinates of the centre of ``cell``."""
        i, j = cell
        return ((j + 0.5) * self.scaling - self.x_center, self.y_center - (i + 0.5) * self.scaling)

    def xy_cell(self, x: float, y: float) -> tuple[int, int]:
        """The cell containing world point ``(x, y)``."""
        i = math.floor((self.y_center - y) / self.scaling)
        j = math.floor((x + self.x_center) / self.scaling)
        return i, j

    def index(self, cell: tuple[int, int]) -> int:
        """Target id of a free cell."""
        return self.cells.index(cell)


def maze_grid(maze_map: Sequence[Sequence[int | str]], scaling: float = 1.0) -> MazeGrid:
    """Build a :class:`MazeGrid` from a gymnasium-robotics maze map."""
    free = np.array([[cell != 1 for cell in row] for row in maze_map], dtype=bool)
    cells = tuple((int(i), int(j)) for i, j in zip(*np.nonzero(free), strict=True))
    if not cells:
        raise ValueError("maze map has no free cell")
    return MazeGrid(free=free, cells=cells, scaling=scaling)


def bfs_next_cells(grid: MazeGrid, target: tuple[int, int]) -> dict[tuple[int, int], tuple[int, int]]:
    """For every free cell connected to ``target``, its next cell on a shortest path there.

    The target maps to itself. Ties between equally short paths go to the neighbour found first
    in the order up, down, left, right, so the table is deterministic.
    """
    n_rows, n_cols = grid.free.shape
    next_cell = {target: target}
    queue = deque([target])
    while queue:
        ci, cj = queue.popleft()
        for di, dj in _NEIGHBOURS:
            ni, nj = ci + di, cj + dj
            if 0 <= ni < n_rows and 0 <= nj < n_cols and grid.free[ni, nj]:
                if (ni, nj) not in next_cell:
                    # BFS from the target: the cell we came from is one step closer to it.
                    next_cell[(ni, nj)] = (ci, cj)
                    queue.append((ni, nj))
    return next_cell


def waypoint_table(grid: MazeGrid) -> list[list[list[tuple[float, float]]]]:
    """Waypoints for every (target id, row, col): the centre of the next cell toward the target.

    Plain nested lists of Python floats: indexing them is cheaper per step than numpy scalars.
    Cells that cannot reach the target (walls, disconnected parts) point at the target itself.
    """
    n_rows, n_cols = grid.free.shape
    table = []
    for target in grid.cells:
        goal_xy = grid.cell_xy(target)
        nxt = bfs_next_cells(grid, target)
        rows = []
        for i in range(n_rows):
            rows.append([grid.cell_xy(nxt[(i, j)]) if (i, j) in nxt else goal_xy
                         for j in range(n_cols)])
        table.append(rows)
    return table


def pd_action(
    position: tuple[float, float], velocity: tuple[float, float], waypoint: tuple[float, float]
) -> tuple[float, float]:
    """PD force toward ``waypoint``, clipped to the action box [-1, 1]^2."""
    ax = KP * (waypoint[0] - position[0]) - KD * velocity[0]
    ay = KP * (waypoint[1] - position[1]) - KD * velocity[1]
    return min(1.0, max(-1.0, ax)), min(1.0, max(-1.0, ay))


class WaypointPlanner:
    """Steers a point mass to a target cell through the maze by way of cell centres.

    Call :meth:`set_target` with a free cell, then :meth:`act` with the current position and
    velocity each step.
    """

    def __init__(self, maze_map: Sequence[Sequence[int | str]], scaling: float = 1.0) -> None:
        self.grid = maze_grid(maze_map, scaling)
        self._table = waypoint_table(self.grid)
        self._target_rows = self._table[0]
        self.target_xy = self.grid.cell_xy(self.grid.cells[0])

    def set_target(
        self, cell: tuple[int, int], xy: tuple[float, float] | None = None
    ) -> tuple[float, float]:
        """Aim at ``cell`` from now on, and inside it at ``xy`` (default: its centre).

        Returns the point aimed at (the new desired goal).
        """
        k = self.grid.index(cell)
        self.target_xy = self.grid.cell_xy(cell) if xy is None else (float(xy[0]), float(xy[1]))
        rows = list(self._table[k])  # shallow copies: the shared table stays untouched
        rows[cell[0]] = list(rows[cell[0]])
        rows[cell[0]][cell[1]] = self.target_xy
        self._target_rows = rows
        return self.target_xy

    def waypoint(self, x: float, y: float) -> tuple[float, float]:
        """Centre of the next cell toward the target (the target itself once in its cell)."""
        i, j = self.grid.xy_cell(x, y)
        n_rows, n_cols = self.grid.free.shape
        if 0 <= i < n_rows and 0 <= j < n_cols:
            return self._target_rows[i][j]
        return self.target_xy

    def act(self, x: float, y: float, vx: float, vy: float) -> tuple[float, float]:
        """Noise-free action toward the current target."""
        return pd_action((x, y), (vx, vy), self.waypoint(x, y))
