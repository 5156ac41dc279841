"""The settings of the `gaze-train` commands that have no config of their own: `overlap`, `report`,
`export`, `sim record`, `sim replay`, `sim calibrate`, and `fit`'s options that are not `FitConfig` fields.

Each field carries its flag, help, default and range (`gaze_common.settings_cli`), and the command's
options are derived from it, as `fit`'s are from `FitConfig` and `eval`'s from `EvalSettings`. This
module imports nothing heavy, so `--help` answers at once.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from gaze_common.cli import key_values
from gaze_common.episodes import episodes_field
from gaze_common.settings_cli import flag, integer
from gaze_train.choices import RenderQuality
from gaze_train.config import NO_GAZE
from gaze_train.sim.tasks import LIBERO_TASKS_PER_SUITE, LiberoSuite

MAX_SIZE = 2048  # camera frames are rendered offscreen, and a frame of 2048x2048 is already 12 MB


@dataclass
class FitRun:
    """`gaze-train fit`'s options that are not training settings (`FitConfig`): what to train on, where
    the settings come from, and what to do with a run already in --output."""

    dataset: Path = field(metadata=flag("LeRobot v3.0 dataset directory.", argument=True))
    gaze: str | None = field(
        default=None,
        metadata=flag(f"none (baseline, lambda 0), uniform, or a gaze-prep sidecar directory ({NO_GAZE})."),
    )
    config: Path | None = field(
        default=None,
        metadata=flag("JSON file with any FitConfig fields (policy nested); flags override it."),
    )
    rename_map: str | None = field(
        default=None,
        metadata=flag(
            "JSON object of dataset feature -> observation.state or action, for a dataset that "
            'names them otherwise, e.g. \'{"state": "observation.state", "actions": "action"}\' '
            "(lerobot's --rename_map)."
        ),
    )
    resume: bool = field(
        default=False,
        metadata=flag(
            "Continue the run in --output from its last checkpoint with its own config.json; flags "
            "given change those settings (printed), e.g. --steps to train longer."
        ),
    )
    overwrite: bool = field(default=False, metadata=flag("Replace an existing run in --output."))
    stop_after: int | None = field(  # tests: interrupt after this step, as a killed run would be
        default=None, metadata=flag("Stop after this step.", hidden=True)
    )


@dataclass
class OverlapSettings:
    """`gaze-train overlap`: which run is measured against which gaze, on which frames."""

    run: Path = field(
        metadata=flag("Run directory (its last checkpoint) or a checkpoint directory.", argument=True)
    )
    dataset: Path = field(metadata=flag("The dataset to measure on."))
    gaze: Path = field(metadata=flag("Gaze sidecar of that dataset."))
    k: int = field(default=10, metadata=flag("Most attended patches per view.", range=integer(1)))
    episodes: str = field(
        default="val", metadata=flag("val (the run's held-out episodes), train, all, or indices 0,3,7.")
    )
    batch_size: int = field(default=32, metadata=flag("Frames per forward pass.", range=integer(1)))
    figures: Path | None = field(
        default=None, metadata=flag("Write a per-camera box plot and per-frame figure grids here.")
    )
    baseline: Path | None = field(
        default=None, metadata=flag("A baseline run (e.g. lambda 0) shown next to this one in --figures.")
    )
    frames: int = field(
        default=4,
        metadata=flag("Frames drawn in --figures.", range=integer(0, note="0 = only the box plot")),
    )
    independent: list[Path] | None = field(
        default=None,
        metadata=flag(
            "Also measure against this sidecar (repeatable), e.g. a saliency and a center sidecar: "
            "gaze the run was not trained on, reported alongside."
        ),
    )


@dataclass
class ReportSettings:
    """`gaze-train report`: the runs compared and where the report goes."""

    runs: list[Path] = field(metadata=flag("Run directories to compare.", argument=True))
    out: Path = field(default=Path("report"), metadata=flag("Folder for report.md and its PNG plots."))


@dataclass
class ExportSettings:
    """`gaze-train export`: the checkpoint written as its base lerobot type."""

    checkpoint: Path = field(
        metadata=flag(
            "A lerobot-train output, checkpoint or pretrained_model directory of a gaze_* policy, or a "
            "gaze-train run or checkpoint of a lerobot backbone.",
            argument=True,
        )
    )
    out: Path = field(metadata=flag("Directory to write the base-type checkpoint to.", short="-o"))
    overwrite: bool = field(default=False, metadata=flag("Replace --out if it exists."))


@dataclass
class SimRecordSettings:
    """`gaze-train sim record`: which scripted demonstrations are recorded, and how they are rendered."""

    task: str = field(
        metadata=flag(
            "lift, stack, pick, pick:<red|green>, pickplace, pickplace:<milk|bread|cereal|can>, "
            "<libero suite>:<id>, a LIBERO suite (libero_spatial: its 10 tasks) or a comma-separated list."
        )
    )
    episodes: int = field(metadata=flag("Successful episodes to keep per task.", range=integer(1)))
    out: Path = field(metadata=flag("New dataset directory."))
    cameras: str | None = field(
        default=None,
        metadata=flag(
            "KEY=SCENE_CAMERA,... (default: agentview as observation.images.image and "
            "robot0_eye_in_hand as observation.images.wrist_image)."
        ),
    )
    size: int = field(
        default=128, metadata=flag("Square image size.", range=integer(1, MAX_SIZE, up_to=True))
    )
    seed: int = field(default=0, metadata=flag("First seed; attempt k uses seed + k.", range=integer(0)))
    max_steps: int = field(default=300, metadata=flag("Step limit per attempt.", range=integer(1)))
    control_freq: int = field(
        default=20, metadata=flag("Policy steps per second (the dataset's fps).", range=integer(1))
    )
    workers: int = field(
        default=1,
        metadata=flag("Processes running the expert, each with its own renderer (1).", range=integer(1)),
    )
    render_quality: RenderQuality = field(
        default=RenderQuality.full,
        metadata=flag(
            "full: the scene's own rendering; fast: no multisampling or reflections (~2.5x faster "
            "on CPU, other images; kept in meta/sim.json, and eval renders the same way)."
        ),
    )

    def camera_map(self) -> dict[str, str] | None:
        """--cameras as dataset key -> scene camera (None: the scene's defaults)."""
        if not self.cameras:
            return None
        return key_values(self.cameras.split(","), "--cameras")


@dataclass
class SimReplaySettings:
    """`gaze-train sim replay`: the recorded episodes whose actions are played again."""

    dataset: Path = field(metadata=flag("A dataset written by `gaze-train sim record`.", argument=True))
    episodes: str | None = episodes_field()


@dataclass
class SimCalibrateSettings:
    """`gaze-train sim calibrate`: the LIBERO scene measured, and the file written."""

    suite: LiberoSuite = field(metadata=flag("The LIBERO suite whose cameras are measured."))
    out: Path = field(metadata=flag("Calibration file to write (JSON, data_specs/calibration.md)."))
    size: int = field(
        default=256,
        metadata=flag(
            "Image size of the dataset (public LeRobot LIBERO: 256).", range=integer(1, MAX_SIZE, up_to=True)
        ),
    )
    task: int = field(
        default=0,
        metadata=flag(
            "Task whose scene is measured (the suite shares the cameras).",
            range=integer(0, LIBERO_TASKS_PER_SUITE),
        ),
    )
