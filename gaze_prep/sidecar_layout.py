"""The sidecar directory as a job sees it: the manifest it builds, the job file, resume and clearing.

Every manifest field is set here: `job_manifest` is what a job will produce (its identity: a rerun with
the same one resumes or finds the work done), `published_manifest` adds the outcome (`episodes` counts,
`created`, `runtime`) that consolidation writes. `identity` compares the two forms, so resuming never depends on
fields that only the outcome has.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from gaze_common.errors import SidecarError
from gaze_common.io import write_text_atomic
from gaze_common.lerobot_io import LeRobotReader
from gaze_common.sidecar import EPISODES, FRAMES, MANIFEST, SPEC_VERSION, WORK, ZARR
from gaze_prep import __version__
from gaze_prep.settings import AnnotateSettings
from gaze_prep.sidecar_write import error_path

JOB_FILE = "job.json"
SLURM_LOGS = ".slurm"  # job scripts, Slurm logs and datatrove stats of `--executor slurm`, kept


def job_file(out: Path) -> Path:
    return out / WORK / JOB_FILE


# -------------------------------------------------------------------------------------------- manifest
def job_manifest(
    settings: AnnotateSettings,
    reader: LeRobotReader,
    source_description: dict[str, Any],
    cameras: list[str],
    selected: list[int],
) -> dict[str, Any]:
    """The manifest a job will publish, without its outcome: this is the job's identity."""
    return {
        "spec_version": SPEC_VERSION,
        "tool": {"name": "gaze-prep", "version": __version__},
        "dataset": reader.fingerprint(),
        "cameras": [
            {"key": k, "height": reader.camera(k).height, "width": reader.camera(k).width} for k in cameras
        ],
        "source": source_description,
        "window": {"size": settings.window, "weights": str(settings.weights), "sigma": settings.sigma},
        "patches": {
            "grid": settings.grid,
            "geometry": str(settings.geometry),
            "coverage": str(settings.coverage),
            "order": "row-major",
        },
        "heatmaps": {"size": settings.heatmap_size} if settings.heatmap_size else None,
        "episodes": {"selected": selected},
    }


def published_manifest(manifest: dict[str, Any], annotated: int) -> dict[str, Any]:
    """The job manifest with its outcome: how many selected episodes were annotated, and when."""
    selected = sorted(manifest["episodes"]["selected"])
    return {
        **manifest,
        "episodes": {"selected": selected, "annotated": annotated, "failed": len(selected) - annotated},
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
    }


def identity(manifest: dict[str, Any]) -> str:
    """The job part of a job or published manifest, as a string that compares equal for the same job."""
    job = {k: v for k, v in manifest.items() if k not in ("created", "checksums", "runtime")}  # outcome
    job["episodes"] = {"selected": manifest["episodes"]["selected"]}
    # A minor spec version adds optional fields only (1.3: `runtime`): a sidecar of 1.2 is the same job.
    job["spec_version"] = str(manifest.get("spec_version", "")).split(".")[0]
    return json.dumps(job, sort_keys=True)


# -------------------------------------------------------------------------------------------- job file
@dataclass
class JobFile:
    """`.work/job.json`: everything a worker needs, so a datatrove step carries only this file's path."""

    out: Path
    settings: AnnotateSettings
    reader: LeRobotReader
    cameras: list[str]
    todo: list[int]  # selected episodes that passed the preflight checks
    manifest: dict[str, Any]  # the job manifest (`job_manifest`)

    def to_dict(self) -> dict[str, Any]:
        return {
            "out": str(self.out),
            "settings": self.settings.to_dict(),
            "reader": self.reader.to_dict(),
            "cameras": self.cameras,
            "todo": self.todo,
            "manifest": self.manifest,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> JobFile:
        return cls(
            out=Path(data["out"]),
            settings=AnnotateSettings.from_dict(data["settings"]),
            reader=LeRobotReader.from_dict(data["reader"]),
            cameras=list(data["cameras"]),
            todo=[int(i) for i in data["todo"]],
            manifest=data["manifest"],
        )

    def save(self) -> None:
        write_text_atomic(job_file(self.out), json.dumps(self.to_dict()) + "\n")

    @classmethod
    def load(cls, path: Path) -> JobFile:
        return cls.from_dict(json.loads(path.read_text()))


# ------------------------------------------------------------------------------------ output state
OURS = {ZARR: "directory", WORK: "directory", FRAMES: "file", EPISODES: "file"}  # what clear_output removes


def check_replaceable(out: Path) -> None:
    """Refuse, before anything is removed, an output whose sidecar parts are not plainly ours: a
    symlink (its target is someone else's to delete) or the wrong kind of entry."""
    for name, kind in OURS.items():
        path = out / name
        if path.is_symlink():
            raise SidecarError(
                f"{path} is a symbolic link (to {os.readlink(path)}); gaze-prep replaces only files it "
                "wrote and never deletes through a link; nothing was changed; remove the link or pass "
                "another --output"
            )
        if path.exists() and path.is_dir() != (kind == "directory"):
            raise SidecarError(
                f"{path} is not the {kind} a sidecar has there; gaze-prep does not delete what it did "
                "not write; nothing was changed; move it or pass another --output"
            )


def clear_output(out: Path) -> None:
    """Remove a sidecar and any job state from `out` (files of other tools stay)."""
    check_replaceable(out)
    (out / MANIFEST).unlink(missing_ok=True)  # first: the directory stops being a sidecar at once
    for name in (ZARR, WORK):
        if (out / name).exists():
            shutil.rmtree(out / name)
    for name in (FRAMES, EPISODES):
        (out / name).unlink(missing_ok=True)


def open_output(out: Path, manifest: dict[str, Any], overwrite: bool) -> bool:
    """Make `out` ready for the job with this manifest. False when that job's sidecar is already there.

    An existing sidecar or interrupted job of another identity is refused (naming why) unless
    `overwrite`, which clears it."""
    mine = identity(manifest)
    if overwrite:
        clear_output(out)
    elif (out / MANIFEST).exists():
        existing = json.loads((out / MANIFEST).read_text())
        if identity(existing) == mine:
            return False
        if existing.get("spec_version") != SPEC_VERSION:
            raise SidecarError(
                f"{out}: the sidecar there was written by another gaze-prep (spec "
                f"{existing.get('spec_version')}, this one writes {SPEC_VERSION}); it stays readable; "
                "pass --overwrite to rewrite it"
            )
        if existing.get("dataset") != manifest["dataset"]:
            raise SidecarError(
                f"{out}: the sidecar there was made for another dataset (or this one changed since); "
                "pass --overwrite to recompute it for this dataset, or --name/--output to keep both"
            )
        raise SidecarError(
            f"{out}: a sidecar made with other settings is already there; pass --overwrite to "
            "replace it or --name/--output to write another one"
        )
    elif job_file(out).exists():
        previous = json.loads(job_file(out).read_text())
        if identity(previous["manifest"]) != mine:
            raise SidecarError(
                f"{out}: an interrupted job with other settings is there; rerun it with its own "
                "settings to finish it, or pass --overwrite to start over"
            )
    check_replaceable(out)  # also without --overwrite: consolidation replaces these at the end
    return True


def start_job(job: JobFile, preflight_errors: dict[int, str]) -> None:
    """Create `.work/`: the episodes that failed the preflight are recorded as failed, then the job file."""
    (job.out / WORK / "episodes").mkdir(parents=True, exist_ok=True)
    for index, message in preflight_errors.items():
        write_text_atomic(error_path(job.out, index), message + "\n")
    job.save()


def discard_work(out: Path) -> None:
    """Drop `.work/`: an attempt that left nothing to keep. `out` itself, and the folders above it, go
    when the output's lock is released, if it created them and they are empty (`output_lock`)."""
    shutil.rmtree(out / WORK, ignore_errors=True)
