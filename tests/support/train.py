"""Helpers for the trainer tests: a policy small enough to train in seconds on the tiny dataset, and a
two-step run of it on the tiny dataset's fixations sidecar that a module shares (`FixationsRun`)."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

from gaze_train.config import FitConfig, PolicyConfig

TINY_GRID = 4

# A `--config` file's fields for a run of a few steps on the tiny dataset: a checkpoint every 2 steps,
# one held-out episode, the 4x4 grid of the fixations sidecar.
TINY_RUN = {
    "batch_size": 8,
    "cache_frames": True,
    "log_every": 1,
    "eval_every": 1000,
    "save_every": 2,
    "val_episodes": 1,
    "warmup_steps": 1,
    "policy": {"grid": TINY_GRID, "patch_px": 4, "dim": 32, "depth": 1, "heads": 2, "chunk": 4},
}


class FixationsRun:
    """Under `root`: a copy of the tiny dataset with a fixations sidecar (`prepare`), a `--config` file of
    `TINY_RUN` with `changes`, and a two-step run trained on them (`fit`)."""

    def __init__(self, root: Path, **changes: object):
        self.root = root
        self.dataset = root / "tiny"
        self.sidecar = self.dataset / "gaze" / "fixations"
        self.config = root / "tiny.json"
        self.run = root / "run"
        self.changes = changes

    def prepare(self, tiny_master: Path) -> None:
        from tests.support.prep import annotate_fixations

        shutil.copytree(tiny_master, self.dataset)
        annotate_fixations(self.dataset, self.root, "--patch-grid", str(TINY_GRID))
        self.config.write_text(json.dumps(TINY_RUN | self.changes))

    def fit(self, relative: bool = False) -> None:
        """Train the run; `relative`: from `root`, with relative paths, as a user types them."""
        paths = [self.dataset, self.sidecar, self.config, self.run]
        if relative:
            paths = [p.relative_to(self.root) for p in paths]
        dataset, sidecar, config, run = paths
        here = os.getcwd()
        if relative:
            os.chdir(self.root)
        try:
            train_cli(
                "fit", dataset, "--gaze", sidecar, "--config", config, "--steps", 2, "--output", run,
                "--no-progress",
            )  # fmt: skip
        finally:
            os.chdir(here)


def tiny_policy(**changes) -> PolicyConfig:
    base = dict(grid=TINY_GRID, patch_px=4, dim=32, depth=2, heads=2, chunk=4, n_action_steps=2)
    return PolicyConfig(**{**base, **changes})


def tiny_fit(
    dataset: Path, out: Path, gaze: str = "none", policy: dict | None = None, **changes
) -> FitConfig:
    base = dict(
        dataset=str(dataset),
        gaze=gaze,
        output=str(out),
        steps=40,
        batch_size=16,
        lr=3e-3,
        warmup_steps=5,
        log_every=5,
        eval_every=20,
        save_every=20,
        cache_frames=True,
        val_episodes=1,
    )
    return FitConfig(**{**base, **changes}, policy=tiny_policy(**(policy or {})))


def train_cli(*args, expect: int = 0):
    """`gaze-train ARGS` in-process; asserts the exit code."""
    from typer.testing import CliRunner

    from gaze_train.cli import app

    result = CliRunner().invoke(app, [str(a) for a in args])
    assert result.exit_code == expect, f"exit {result.exit_code}\n{result.stdout}\n{result.stderr}"
    return result


def one_line(result) -> str:
    """The single `error: ...` line a refused command prints."""
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    return lines[0]
