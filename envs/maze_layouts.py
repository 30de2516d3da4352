"""Point-maze layouts as data, and their parsing into wall, goal and reset cells.

A layout is a list of rows (row i = 0 is the top, drawn at the largest y); each cell is
one of the codes of gymnasium-robotics' PointMaze:

    1    wall
    0    free
    "g"  goal cell
    "r"  reset cell (where an episode may start)
    "c"  combined: both a goal and a reset cell

and the same fallback rules decide the goal and reset cells (`parse_layout`): with no
"g"/"r"/"c" at all every free cell is both; with goals but no resets every free cell is
a reset cell; with resets but no goals every free cell is a goal cell; "c" cells are
added to both.

U, MEDIUM, LARGE and the *_DIVERSE_G maps are those of gymnasium-robotics
(PointMaze_UMaze / _Medium / _Large, v3). gymnasium-robotics has no U-maze with diverse
goals; `U_MAZE_DIVERSE_G` is ours, built the way its medium and large ones are: start in
the top-left corner, goals at the far cells of the U (the other three corners).

`BIDIRECTIONAL` and `SQUARE_21X21` are the two mazes of the PCL paper. The paper's
figures are not in its source, so both are reconstructions from the authors' public
experiment layouts:

- `BIDIRECTIONAL` is their `u_maze_bidirectional_large` (13 rows x 8 columns), cell for
  cell: the start in the middle row, one goal at each far end, each reachable only by a
  path that first leads away from it. The paper runs it with 600-step episodes.
- `SQUARE_21X21` is a 21 x 21 map with a wall border and an open inside, the start at
  the centre cell and the 72 goals the cells along the inside of the border
  (19 x 19 interior, 4 * 19 - 4 = 72), 4 attempts each giving the paper's 288. The
  authors' public `square_21x21` has only 20 rows (70 goals) although the paper reports
  72 goals and 288 attempts; we build the true 21 x 21 that matches the paper.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = [
    "BIDIRECTIONAL",
    "COMBINED",
    "GOAL",
    "LARGE_MAZE",
    "LARGE_MAZE_DIVERSE_G",
    "LAYOUTS",
    "MEDIUM_MAZE",
    "MEDIUM_MAZE_DIVERSE_G",
    "RESET",
    "SQUARE_21X21",
    "U_MAZE",
    "U_MAZE_DIVERSE_G",
    "Cells",
    "Layout",
    "parse_layout",
]

GOAL = G = "g"
RESET = R = "r"
COMBINED = C = "c"

Layout = list[list[int | str]]

U_MAZE: Layout = [
    [1, 1, 1, 1, 1],
    [1, 0, 0, 0, 1],
    [1, 1, 1, 0, 1],
    [1, 0, 0, 0, 1],
    [1, 1, 1, 1, 1],
]

U_MAZE_DIVERSE_G: Layout = [
    [1, 1, 1, 1, 1],
    [1, R, 0, G, 1],
    [1, 1, 1, 0, 1],
    [1, G, 0, G, 1],
    [1, 1, 1, 1, 1],
]

MEDIUM_MAZE: Layout = [
    [1, 1, 1, 1, 1, 1, 1, 1],
    [1, 0, 0, 1, 1, 0, 0, 1],
    [1, 0, 0, 1, 0, 0, 0, 1],
    [1, 1, 0, 0, 0, 1, 1, 1],
    [1, 0, 0, 1, 0, 0, 0, 1],
    [1, 0, 1, 0, 0, 1, 0, 1],
    [1, 0, 0, 0, 1, 0, 0, 1],
    [1, 1, 1, 1, 1, 1, 1, 1],
]

MEDIUM_MAZE_DIVERSE_G: Layout = [
    [1, 1, 1, 1, 1, 1, 1, 1],
    [1, R, 0, 1, 1, 0, 0, 1],
    [1, 0, 0, 1, 0, 0, G, 1],
    [1, 1, 0, 0, 0, 1, 1, 1],
    [1, 0, 0, 1, 0, 0, 0, 1],
    [1, G, 1, 0, 0, 1, 0, 1],
    [1, 0, 0, 0, 1, G, 0, 1],
    [1, 1, 1, 1, 1, 1, 1, 1],
]

LARGE_MAZE: Layout = [
    [1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1],
    [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 0, 1],
    [1, 0, 1, 1, 0, 1, 0, 1, 0, 1, 0, 1],
    [1, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 1],
    [1, 0, 1, 1, 1, 1, 0, 1, 1, 1, 0, 1],
    [1, 0, 0, 1, 0, 1, 0, 0, 0, 0, 0, 1],
    [1, 1, 0, 1, 0, 1, 0, 1, 0, 1, 1, 1],
    [1, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0, 1],
    [1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1],
]

LARGE_MAZE_DIVERSE_G: Layout = [
    [1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1],
    [1, R, 0, 0, 0, 1, G, 0, 0, 0, 0, 1],
    [1, 0, 1, 1, 0, 1, 0, 1, 0, 1, 0, 1],
    [1, 0, 0, 0, 0, G, 0, 1, 0, 0, G, 1],
    [1, 0, 1, 1, 1, 1, 0, 1, 1, 1, 0, 1],
    [1, 0, G, 1, 0, 1, 0, 0, 0, 0, 0, 1],
    [1, 1, 0, 1, 0, 1, 0, 1, 0, 1, 1, 1],
    [1, 0, 0, 1, G, 0, G, 1, 0, G, 0, 1],
    [1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1],
]

BIDIRECTIONAL: Layout = [
    [1, 1, 1, 1, 1, 1, 1, 1],
    [1, G, 0, 0, 0, 0, 0, 1],
    [1, 1, 1, 1, 1, 1, 0, 1],
    [1, 1, 1, 1, 1, 1, 0, 1],
    [1, 1, 1, 1, 1, 1, 0, 1],
    [1, 1, 1, 1, 1, 1, 0, 1],
    [1, R, 0, 0, 0, 0, 0, 1],
    [1, 1, 1, 1, 1, 1, 0, 1],
    [1, 1, 1, 1, 1, 1, 0, 1],
    [1, 1, 1, 1, 1, 1, 0, 1],
    [1, 1, 1, 1, 1, 1, 0, 1],
    [1, G, 0, 0, 0, 0, 0, 1],
    [1, 1, 1, 1, 1, 1, 1, 1],
]


def _square_maze(size: int) -> Layout:
    """A size x size map: wall border, open inside, start at the centre, goals on the
    inner ring along the border."""
    layout: Layout = [[1] * size for _ in range(size)]
    for i in range(1, size - 1):
        for j in range(1, size - 1):
            on_ring = i in (1, size - 2) or j in (1, size - 2)
            layout[i][j] = G if on_ring else 0
    layout[size // 2][size // 2] = R
    return layout


SQUARE_21X21: Layout = _square_maze(21)

#: the registered mazes by short name (`point_maze/<name>`)
LAYOUTS: dict[str, Layout] = {
    "u": U_MAZE,
    "medium": MEDIUM_MAZE,
    "large": LARGE_MAZE,
    "u_diverse_g": U_MAZE_DIVERSE_G,
    "medium_diverse_g": MEDIUM_MAZE_DIVERSE_G,
    "large_diverse_g": LARGE_MAZE_DIVERSE_G,
    "bidirectional": BIDIRECTIONAL,
    "square21": SQUARE_21X21,
}

_CODES = (0, 1, GOAL, RESET, COMBINED)


class Cells(NamedTuple):
    """A parsed layout: (row, col) index arrays of shape [n, 2], int32, row-major order."""

    walls: np.ndarray
    free: np.ndarray
    goals: np.ndarray
    resets: np.ndarray


def parse_layout(layout: Layout) -> Cells:
    """Wall, free, goal and reset cells of a layout, with gymnasium-robotics' fallbacks.

    Raises ValueError for a ragged map, an unknown cell code, a map narrower than
    3 x 3, or one with no free cell.
    """
    rows = len(layout)
    if rows < 3 or any(not isinstance(row, list | tuple) for row in layout):
        raise ValueError("a maze layout must be a list of at least 3 rows")
    cols = len(layout[0])
    if cols < 3 or any(len(row) != cols for row in layout):
        raise ValueError("every row of a maze layout must have the same length (>= 3)")
    by_code: dict[object, list[tuple[int, int]]] = {code: [] for code in _CODES}
    for i, row in enumerate(layout):
        for j, code in enumerate(row):
            if code not in by_code or isinstance(code, bool):
                raise ValueError(
                    f"maze cell ({i}, {j}) is {code!r}; use 1 (wall), 0 (free), "
                    f"{GOAL!r} (goal), {RESET!r} (reset) or {COMBINED!r} (both)"
                )
            by_code[code].append((i, j))
    empty, goals, resets, combined = (by_code[k] for k in (0, GOAL, RESET, COMBINED))
    free = sorted(empty + goals + resets + combined)
    if not free:
        raise ValueError("a maze layout needs at least one free cell")
    if not goals and not resets and not combined:
        combined = empty
    elif not resets and not combined:
        resets = empty
    elif not goals and not combined:
        goals = empty
    goals, resets = sorted(goals + combined), sorted(resets + combined)
    if not goals or not resets:
        raise ValueError("a maze layout needs at least one goal cell and one reset cell")

    def index(cells: list[tuple[int, int]]) -> np.ndarray:
        return np.asarray(cells, np.int32).reshape(-1, 2)

    return Cells(index(by_code[1]), index(free), index(goals), index(resets))
