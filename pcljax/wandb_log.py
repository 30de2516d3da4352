"""Weights & Biases logging of a training run (the `wandb` extra), beside TensorBoard:
every evaluation's scalars as TensorBoard gets them (`summary.scalars`), the resolved
config, and the coverage and goal figures at the end, in a W&B run named after the run
folder whose local files live in `RUN/wandb`. A resumed run continues the same W&B run
(its id is kept in `RUN/wandb/run-id`) and leaves out the records W&B already has (a
resume recomputes them to the same values). `WANDB_MODE=offline` keeps it all local
(`wandb sync RUN/wandb/offline-run-*` uploads it later).
"""

from __future__ import annotations

import os
from pathlib import Path

from pcljax import io
from pcljax.config import TrainConfig
from pcljax.config_files import to_dict
from pcljax.summary import scalars

#: the W&B run id of a run folder, under its `wandb` folder
ID_FILE = "run-id"


def available() -> bool:
    """Whether the `wandb` extra is installed."""
    try:
        import wandb  # noqa: F401
    except ImportError:
        return False
    return True


def login_problem() -> str | None:
    """Why W&B could not log now (online, no API key: W&B's own line), or None (in a
    terminal W&B asks for the key)."""
    import wandb

    if os.environ.get("WANDB_MODE") in ("offline", "disabled", "dryrun"):
        return None
    try:
        wandb.login(verify=False)
    except wandb.errors.Error as error:
        return str(error).strip().splitlines()[0]
    return None


class WandbLog:
    """One run folder's W&B run, in `project`: `log` each metrics record, `finish` with
    the figures. `logged_until`: the env step up to which an earlier process of this run
    logged (its records are not logged again)."""

    def __init__(self, project: str, out: Path, config: TrainConfig,
                 logged_until: int | None = None):
        import wandb

        folder = out / "wandb"
        folder.mkdir(exist_ok=True)
        id_file = folder / ID_FILE
        run_id = id_file.read_text().strip() if id_file.is_file() else None
        self.run = wandb.init(project=project, dir=out, name=out.name, id=run_id,
                              resume="allow", config=to_dict(config))
        io.write_atomic(id_file, self.run.id + "\n")
        self.logged_until = logged_until
        self.step: int | None = None

    def log(self, record: dict) -> None:
        if self.logged_until is not None and record["step"] <= self.logged_until:
            return
        self.run.log(scalars(record), step=record["step"])
        self.step = record["step"]

    def finish(self, figures: list[Path], failed: bool = False) -> None:
        """Log the PNGs among `figures` (`figures/<name>`, at the last step) and end the
        run (`failed`: as failed, with exit code 1)."""
        import wandb

        images = {f"figures/{path.stem}": wandb.Image(str(path))
                  for path in figures if path.suffix == ".png"}
        if images:
            self.run.log(images, step=self.step)
        self.run.finish(exit_code=1 if failed else 0)
