"""Shared test helpers: run the CLI in-process and read sidecar arrays."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import zarr
from typer.testing import CliRunner

from gaze_prep.cli import app
from tests.support.datasets import TINY_CAMERAS, TINY_LENGTHS, square_center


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


def edit_info(dataset: Path, **changes) -> None:
    """Rewrite fields of a dataset's meta/info.json (to make it wrong on purpose)."""
    path = dataset / "meta" / "info.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), **changes}))


def redeclare_camera_size(dataset: Path, camera: str = "observation.images.front") -> None:
    """Make `dataset` another dataset to a sidecar's fingerprint while its data stay consistent: declare
    the camera at twice its height in meta/info.json (`check_data` reads the index columns only, so it
    still opens; an fps edit is now refused against the timestamps before any sidecar is read)."""
    path = dataset / "meta" / "info.json"
    info = json.loads(path.read_text())
    feature = info["features"][camera]
    axis = 1 if (feature.get("names") or [""])[0] == "channels" else 0
    feature["shape"][axis] *= 2
    path.write_text(json.dumps(info))


def fixation_table(path: Path) -> Path:
    """One fixation per frame and camera on the tiny dataset's moving square."""
    rows = []
    index = 0
    for ep, length in enumerate(TINY_LENGTHS):
        for t in range(length):
            for c, (key, size) in enumerate(TINY_CAMERAS.items()):
                x, y = square_center(index, size, shift=7 * c)
                rows.append({"episode_index": ep, "frame_index": t, "camera": key, "x": x, "y": y})
            index += 1
    pq.write_table(pa.Table.from_pylist(rows), path)
    return path


def annotate_fixations(dataset: Path, tmp_path: Path, *extra: str | Path) -> Path:
    """`annotate --source fixations` of the tiny dataset with `fixation_table`, no temporal window."""
    fix = fixation_table(tmp_path / "fix.parquet")
    cli(
        "annotate",
        dataset,
        "--source",
        "fixations",
        "--fixations",
        fix,
        "--window",
        "0",
        "--no-progress",
        *extra,
    )
    return dataset / "gaze" / "fixations"
