"""How far along the toy maze a curriculum's behaviour goals reach, by training step.

A goal's distance is the length, in cells, of the maze's path from the start cell to
the goal's cell (breadth-first over the open edges of the layout); the far cell (9, 9)
of `square_large` lies 22 cells from the origin. Per run and evaluation record, the
90th percentile of the distances of the goals its episodes pursued (`chosen_goals` of
`metrics.jsonl`) says where the curriculum's frontier is. A curriculum that proposes
goals it has never seen reached (PCL's candidates from the goal box, `box`) may pursue
far goals and fail them: `--reached` counts only the goals of episodes that succeeded
(`chosen_success`; trust it in folders written since 5f5639a, where each ended
episode's goal is recorded beside its outcome, not the next episode's):

    python -m benchmarks.toy_frontier RUN_FOLDER [RUN_FOLDER ...] [--every 25] [--reached]
"""

from __future__ import annotations

import argparse
from collections import deque

import numpy as np

from envs.toy_maze import LAYOUTS, parse_layout
from pcljax import io


def path_distances(layout: str) -> np.ndarray:
    """[W, H] path length in cells from the layout's first start cell (-1: unreachable)."""
    walls = parse_layout(LAYOUTS[layout])
    width, height = walls.free.shape
    distance = -np.ones((width, height), int)
    start = tuple(int(c) for c in walls.starts[0])
    distance[start] = 0
    queue = deque([start])
    while queue:
        x, y = queue.popleft()
        for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            nx, ny = x + dx, y + dy
            if not (0 <= nx < width and 0 <= ny < height) or distance[nx, ny] >= 0:
                continue
            wall = walls.vertical[max(x, nx), y] if dx else walls.horizontal[x, max(y, ny)]
            if not wall:
                distance[nx, ny] = distance[x, y] + 1
                queue.append((nx, ny))
    return distance


def reached_mask(record: dict, run_index: int, episodes: int) -> np.ndarray:
    """Which of a record's `episodes` chosen goals of run `run_index` were reached
    (`chosen_success`); all False where the record gives no outcome for each."""
    runs = record.get("chosen_success") or []
    success = np.asarray(runs[run_index] if run_index < len(runs) else [])
    return success > 0 if len(success) == episodes else np.zeros(episodes, bool)


def frontier(run: str | list[dict], distance: np.ndarray, quantile: float = 90.0,
             reached: bool = False) -> list[tuple[int, list[float]]]:
    """(step, per run the `quantile` percentile of its chosen goals' path distances; with
    `reached`, of those its episodes reached (`reached_mask`); nan where there are none)
    of a run folder or of its records already read."""
    width, height = distance.shape
    rows = []
    for record in io.read_metrics(run) if isinstance(run, str) else run:
        per_run = []
        for k, goals in enumerate(record["chosen_goals"]):
            cells = np.round(np.asarray(goals, float).reshape(-1, 2)).astype(int)
            cells = np.clip(cells, 0, [width - 1, height - 1])
            if reached:
                cells = cells[reached_mask(record, k, len(cells))]
            per_run.append(float(np.percentile(distance[cells[:, 0], cells[:, 1]], quantile))
                           if len(cells) else float("nan"))
        rows.append((record["step"], per_run))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="run folders of toy-maze trainings")
    parser.add_argument("--layout", default="square_large", choices=sorted(LAYOUTS))
    parser.add_argument("--every", type=int, default=25, help="print every N-th record")
    parser.add_argument("--reached", action="store_true",
                        help="only the goals of episodes that succeeded")
    args = parser.parse_args()
    if args.every < 1:
        parser.error(f"--every must be >= 1, got {args.every}")
    records = {run: list(io.read_metrics(run)) for run in args.runs}
    for run, run_records in records.items():
        if args.reached and not any("chosen_success" in r for r in run_records):
            parser.error(f"{run} records no episode outcomes (chosen_success): "
                         "written before pcljax recorded them")
    distance = path_distances(args.layout)
    print(f"the farthest cell lies {distance.max()} cells from the start")
    for run, run_records in records.items():
        rows = frontier(run_records, distance, reached=args.reached)
        print(run)
        for step, per_run in rows[::args.every] + rows[-1:]:
            print(f"  {step:>8}  {' '.join(f'{d:4.0f}' for d in per_run)}")


if __name__ == "__main__":
    main()
