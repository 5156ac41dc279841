"""`gaze-prep validate`: every way a sidecar breaks `data_specs/gaze-sidecar.md`, as messages.

The reader (`gaze_common.sidecar`) refuses what would mislead a trainer, at the first problem; this reads
the whole sidecar and lists each problem: the manifest against its JSON schema, every row, the Parquet
tables, the checksums the manifest recorded, and optionally the dataset's fingerprint.
"""

from __future__ import annotations

import hashlib
import json
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from gaze_common.errors import SidecarError
from gaze_common.sidecar import (
    FRAMES,
    MANIFEST,
    ROWS_PER_CHUNK,
    SPEC_VERSION,
    ArrayDigests,
    GazeSidecar,
    describe_row,
    not_distributions,
)


def manifest_schema() -> dict[str, Any]:
    return json.loads(resources.files("gaze_prep").joinpath("schema/manifest.schema.json").read_text())


def validate(path: str | Path, fingerprint: dict[str, Any] | None = None) -> list[str]:
    """Every way the sidecar breaks the spec, as messages; empty when it is valid."""
    import jsonschema

    path = Path(path)
    try:  # the schema first: it names a malformed field better than the reader can
        manifest = json.loads((path / MANIFEST).read_text())
        if str(manifest.get("spec_version", "")).split(".")[0] == SPEC_VERSION.split(".")[0]:
            jsonschema.validate(manifest, manifest_schema())
    except jsonschema.ValidationError as exc:
        where = "/".join(map(str, exc.absolute_path)) or "(top level)"
        return [f"manifest.json: {where}: {exc.message}"]
    except (OSError, json.JSONDecodeError, AttributeError):
        pass  # missing, not JSON or not an object: the reader below says which
    try:
        sidecar = GazeSidecar(path, cache_bytes=0)
        return _validate_open(sidecar, fingerprint)
    except SidecarError as exc:  # unreadable: nothing further can be checked
        return [str(exc)]


def _validate_open(sidecar: GazeSidecar, fingerprint: dict[str, Any] | None) -> list[str]:
    problems = []
    manifest = sidecar.manifest
    total = len(sidecar)
    bad_rows, first = 0, None
    digests = ArrayDigests(["patches"])
    for start in range(0, total, ROWS_PER_CHUNK):
        block = sidecar.read("patches", slice(start, start + ROWS_PER_CHUNK))
        digests.update("patches", block)
        bad = not_distributions(block)
        bad_rows += int(bad.sum())
        if first is None and bad.any():
            row, cam = np.argwhere(bad)[0]
            first = (start + int(row), int(cam), block[row, cam])
    if first is not None:
        index, cam, row = first
        episode, frame = sidecar.locate(index)
        problems.append(
            f"patches: row {index} (episode {episode} frame {frame}) camera "
            f"{manifest['cameras'][cam]['key']} is not a distribution ({describe_row(row)}); "
            f"{bad_rows} such rows"
        )
    frames = sidecar.table(FRAMES, ["index", "episode_index", "frame_index"])
    if frames.num_rows != total or not np.array_equal(frames["index"].to_numpy(), np.arange(total)):
        problems.append(f"frames.parquet: index column is not 0..{total - 1} in order")
    episodes = sidecar.episodes()
    lengths = manifest["dataset"]["episode_lengths"]
    if episodes.num_rows != len(lengths) or episodes["length"].to_pylist() != lengths:
        problems.append("episodes.parquet: episodes or lengths disagree with the manifest")
    statuses = set(episodes["status"].to_pylist()) - {"ok", "failed", "not_selected"}
    if statuses:
        problems.append(f"episodes.parquet: unknown status {sorted(statuses)}")
    try:
        sidecar.check_has_valid()
    except SidecarError as exc:
        problems.append(str(exc))
    problems += _checksum_problems(sidecar, digests)
    if fingerprint is not None:
        try:
            sidecar.check_dataset(fingerprint)
        except SidecarError as exc:
            problems.append(str(exc))
    return problems


def _checksum_problems(sidecar: GazeSidecar, digests: ArrayDigests) -> list[str]:
    """Arrays whose content differs from the checksums the manifest recorded (rows reversed, cameras
    swapped, values edited). A sidecar from before spec 1.2 records none and is not checked."""
    recorded: dict[str, str] = sidecar.manifest.get("checksums") or {}
    problems = []
    for name, expected in recorded.items():
        if name not in digests.hashes:
            digests.hashes[name] = hashlib.sha256()
            for start in range(0, len(sidecar), ROWS_PER_CHUNK):
                digests.update(name, sidecar.read(name, slice(start, start + ROWS_PER_CHUNK)))
        if digests.hexdigest(name) != expected:
            problems.append(
                f"{name}: content differs from the checksum in manifest.json (rows reordered, cameras "
                "swapped or values changed since annotation); re-run gaze-prep annotate --overwrite"
            )
    return problems
