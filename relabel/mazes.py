"""Extents of gymnasium-robotics' mazes, so a spec's goals can be checked where it names its maze.

A maze map of R rows and C columns of cells of size s is centred on the origin (gymnasium-
robotics' ``Maze``): x lies in [-C s / 2, C s / 2] and y in [-R s / 2, R s / 2], outer walls
included. PointMaze cells are 1 wide, AntMaze cells 4::

    maze     rows x cols   PointMaze x, y        AntMaze x, y
    umaze    5 x 5         [-2.5, 2.5]^2          [-10, 10]^2
    open     5 x 7         [-3.5, 3.5] x [-2.5, 2.5]  [-14, 14] x [-10, 10]
    medium   8 x 8         [-4, 4]^2              [-16, 16]^2
    large    9 x 12        [-6, 6] x [-4.5, 4.5]  [-24, 24] x [-18, 18]
"""

from __future__ import annotations

import re
from dataclasses import dataclass

MAZE_CELLS = {"umaze": (5, 5), "open": (5, 7), "medium": (8, 8), "large": (9, 12)}
CELL_SIZE = {"PointMaze": 1.0, "AntMaze": 4.0}
#: which robot's mazes a built-in generator's data lives in
GENERATOR_ROBOT = {"pointmaze": "PointMaze", "antmaze-shaped": "AntMaze"}
_ENV_ID = re.compile(r"^(PointMaze|AntMaze)_(UMaze|Open|Medium|Large)(_Diverse_GR?)?-v\d+$")


@dataclass(frozen=True)
class Extent:
    """Where positions of one maze lie: |x| <= half_x and |y| <= half_y."""

    name: str  # e.g. "PointMaze medium"
    half_x: float
    half_y: float

    def contains(self, x: float, y: float) -> bool:
        return abs(x) <= self.half_x and abs(y) <= self.half_y

    def describe(self) -> str:
        x, y = self.half_x, self.half_y
        return f"the {self.name} maze spans x in [{-x:g}, {x:g}], y in [{-y:g}, {y:g}]"


def maze_extent(robot: str, maze: str) -> Extent | None:
    """The extent of ``robot``'s (PointMaze, AntMaze) maze ``maze`` (umaze, open, medium, large)."""
    if robot not in CELL_SIZE or maze not in MAZE_CELLS:
        return None
    rows, cols = MAZE_CELLS[maze]
    size = CELL_SIZE[robot]
    return Extent(f"{robot} {maze}", cols * size / 2, rows * size / 2)


def env_extent(env_id: str) -> Extent | None:
    """The extent of a gymnasium-robotics maze env id (``PointMaze_Medium-v3``), else None."""
    m = _ENV_ID.match(env_id)
    return maze_extent(m.group(1), m.group(2).lower()) if m else None
