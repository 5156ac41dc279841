"""Plan an annotation job: resolve and check the settings, dataset, cameras and episodes; write nothing."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gaze_common.episodes import parse_episodes
from gaze_common.errors import DatasetError, EpisodeError
from gaze_common.lerobot_io import LeRobotReader
from gaze_common.patches import Coverage, Geometry
from gaze_prep.bounds import check_grid_fits, check_settings
from gaze_prep.errors import GazePrepError
from gaze_prep.settings import AnnotateSettings
from gaze_prep.sidecar_layout import JobFile, job_file, job_manifest
from gaze_prep.sources import build_source
from gaze_prep.sources.base import GazeSource


@dataclass
class Job:
    """A planned job: resolved settings, the parsed dataset, and the manifest it will produce."""

    settings: AnnotateSettings
    reader: LeRobotReader
    source: GazeSource
    out: Path
    cameras: list[str]
    selected: list[int]
    manifest: dict[str, Any]
    preflight_errors: dict[int, str]

    @property
    def job_file(self) -> Path:
        return job_file(self.out)

    @property
    def todo(self) -> list[int]:
        """The selected episodes that passed the preflight checks."""
        return [i for i in self.selected if i not in self.preflight_errors]

    def frames_selected(self) -> int:
        return sum(self.reader.episode(i).length for i in self.selected)

    def for_workers(self) -> JobFile:
        return JobFile(self.out, self.settings, self.reader, self.cameras, self.todo, self.manifest)


def plan(settings: AnnotateSettings) -> Job:
    """Resolve and check a job without writing anything."""
    check_name(settings.name)
    check_settings(settings)
    # Built before the dataset is read: a bad source option is reported at once.
    source = build_source(settings.source, settings.source_options)
    if settings.coverage is Coverage.floor and settings.geometry is not Geometry.stretch:
        raise GazePrepError(
            "--coverage floor reproduces the paper's Algorithm 1 and needs --geometry stretch"
        )
    reader = LeRobotReader.open(settings.dataset)
    reader.check_data()  # total_frames and fps against the data, before any work
    if not reader.cameras:
        raise DatasetError(f"{reader.root}: the dataset has no video or image features to annotate")
    cameras = settings.cameras or [c.key for c in reader.cameras]
    repeated = sorted({key for key in cameras if cameras.count(key) > 1})
    if repeated:
        raise GazePrepError(f"--cameras names {', '.join(repeated)} more than once")
    for key in cameras:
        reader.camera(key)  # raises with the list of cameras
    check_grid_fits(settings.grid, reader, cameras)
    selected = parse_episodes(settings.episodes, [e.index for e in reader.episodes])
    if not selected:
        raise DatasetError(f"{reader.root}: no episodes selected")
    source.prepare(reader, cameras)
    preflight: dict[int, str] = {}
    for index in selected:
        try:
            reader.check_episode(reader.episode(index), cameras)
        except EpisodeError as exc:
            preflight[index] = str(exc)
    if preflight and not settings.skip_errors:
        first = next(iter(preflight.values()))
        more = f" (and {len(preflight) - 1} more episodes)" if len(preflight) > 1 else ""
        raise DatasetError(
            f"{reader.root}: {first}{more}; nothing was written; fix the dataset or pass "
            "--skip-errors to annotate the other episodes"
        )
    name = settings.name or settings.source
    out = Path(settings.output) if settings.output else reader.root / "gaze" / name
    check_output_outside_dataset(out, reader.root)
    manifest = job_manifest(settings, reader, source.describe(), cameras, selected)
    return Job(settings, reader, source, out, cameras, selected, manifest, preflight)


def check_name(name: str | None) -> None:
    """`--name` is a plain name under DATASET/gaze/ (`../x` or `a/b` would write elsewhere: --output is
    for that)."""
    if name is not None and (not name or name in (".", "..") or "/" in name or "\\" in name or "\0" in name):
        raise GazePrepError(
            f"--name {name!r}: a sidecar name is a plain folder name under DATASET/gaze/ (no '/' or '..'); "
            "pass --output DIR to write the sidecar elsewhere"
        )


DATASET_FOLDERS = ("data", "videos", "meta")  # what LeRobot reads: a sidecar there breaks the dataset


def check_output_outside_dataset(out: Path, root: Path) -> None:
    """Refuse an output inside the dataset's own folders (through symlinks too): LeRobot would read the
    sidecar's Parquet files as dataset files, and the dataset would no longer load."""
    target = Path(os.path.realpath(out))
    if target == Path(os.path.realpath(root)):
        raise GazePrepError(
            f"--output {out}: the dataset's own root, where the sidecar's files would land beside data/ "
            "and meta/; nothing was written; choose a folder of its own (the default is "
            "DATASET/gaze/NAME)"
        )
    for folder in DATASET_FOLDERS:
        inside = Path(os.path.realpath(root / folder))
        if target == inside or target.is_relative_to(inside):
            raise GazePrepError(
                f"--output {out}: inside the dataset's {folder}/ folder ({inside}), where LeRobot would "
                "read the sidecar's files as its own; nothing was written; choose a folder outside "
                f"{', '.join(f + '/' for f in DATASET_FOLDERS)} (the default is DATASET/gaze/NAME)"
            )


def describe_plan(job: Job, workers: int, executor: str) -> str:
    """The plan as the lines `annotate` prints before it starts (and all `--dry-run` prints)."""
    cams = ", ".join(f"{k} ({job.reader.camera(k).width}x{job.reader.camera(k).height})" for k in job.cameras)
    lines = [
        f"dataset   {job.reader.root} (LeRobot {job.reader.codebase_version}, {job.reader.fps} fps, "
        f"{len(job.reader.episodes)} episodes, {job.reader.total_frames} frames)",
        f"cameras   {cams}",
        f"episodes  {len(job.selected)} selected, {job.frames_selected()} frames"
        + (f", {len(job.preflight_errors)} unreadable (skipped)" if job.preflight_errors else ""),
        f"source    {job.settings.source} {json.dumps(job.manifest['source']['config'])}",
        f"window    T={job.settings.window} {job.settings.weights} (sigma {job.settings.sigma})",
        f"patches   {job.settings.grid}x{job.settings.grid}, {job.settings.geometry}, {job.settings.coverage}",
        f"output    {job.out}",
        f"executor  {executor}, {workers} worker(s)",
    ]
    lines += [f"note      {line}" for line in job.source.notes()]
    return "\n".join(lines)
