"""Shared test helpers: run the CLI in-process and read sidecar arrays."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import zarr
from typer.testing import CliRunner

from gaze_prep.cli import app


def cli(*args: str | Path, expect: int | None = 0):
    result = CliRunner().invoke(app, [str(a) for a in args])
    if expect is not None:
        assert result.exit_code == expect, (
            f"exit {result.exit_code}\nstdout:\n{result.stdout}\nstderr:\n{result.stderr}"
        )
    return result


def arrays(sidecar: Path) -> dict[str, np.ndarray]:
    group = zarr.open_group(str(sidecar / "gaze.zarr"), mode="r")
    return {name: group[name][:] for name in group.array_keys()}
