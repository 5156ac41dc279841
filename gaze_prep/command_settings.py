"""The settings of the `gaze-prep` commands that read a sidecar or serve a dataset: `validate`, `inspect`,
`render`, `view` and `collect` (`annotate`'s are in `settings.py`, `finetune-glc`'s in
`finetune_settings.py`).

Each field carries its flag, help, default and range (`gaze_common.settings_cli`), and the command's
options are derived from it. This module imports nothing heavy, so `--help` answers at once.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from gaze_common.episodes import episodes_field
from gaze_common.settings_cli import flag, integer


@dataclass
class SidecarArgument:
    """The sidecar a command reads."""

    sidecar: Path = field(metadata=flag("Sidecar directory (holds manifest.json).", argument=True))


@dataclass
class SidecarDataset:
    """The dataset of the sidecar a command draws on."""

    dataset: Path | None = field(
        default=None, metadata=flag("Dataset directory (default: the sidecar's grandparent).")
    )


@dataclass
class ValidateSettings:
    """`gaze-prep validate`: what the sidecar is checked against besides its spec."""

    dataset: Path | None = field(
        default=None, metadata=flag("Also check that the sidecar matches this dataset.")
    )


@dataclass
class RenderSettings:
    """`gaze-prep render`: which episode is drawn, and into what."""

    episode: int = field(metadata=flag("Episode index to render.", range=integer(0)))
    out: Path | None = field(default=None, metadata=flag("Output folder (default: SIDECAR/render)."))
    frames: int = field(
        default=8, metadata=flag("Frames in the PNG grid (evenly spaced).", range=integer(1, 64, up_to=True))
    )
    mp4: bool = field(default=False, metadata=flag("Also write an MP4 of every frame."))


@dataclass
class ViewSettings:
    """`gaze-prep view`: which episodes go into the recording, with which run's attention."""

    episodes: str | None = episodes_field()
    run: Path | None = field(
        default=None,
        metadata=flag("A gaze-train run (or checkpoint): also its attention and per-frame top-k overlap."),
    )
    k: int = field(
        default=10, metadata=flag("k of the top-k overlap (as gaze-train overlap).", range=integer(1))
    )
    out: Path | None = field(default=None, metadata=flag("Recording to write (default: SIDECAR/view.rrd)."))
    device: str = field(default="cpu", metadata=flag("Device for the run's policy: cpu, cuda, ..."))
    spawn: bool = field(default=False, metadata=flag("Open rerun's viewer on the recording."))


PORT_LIMIT = 65536


@dataclass
class CollectSettings:
    """`gaze-prep collect`: which clips the page plays, where recordings go, where the server listens."""

    dataset: Path = field(
        metadata=flag("LeRobot v3.0 dataset whose episode videos the page plays.", argument=True)
    )
    out: Path | None = field(
        default=None,
        metadata=flag("Recordings and their merged fixations.parquet (default: DATASET/gaze/collected)."),
    )
    episodes: str | None = episodes_field()
    cameras: list[str] | None = field(
        default=None, metadata=flag("Comma-separated camera keys (default: every video camera).", comma=True)
    )
    host: str = field(
        default="127.0.0.1", metadata=flag("Address to listen on (0.0.0.0 opens it to the network).")
    )
    port: int = field(
        default=8765,
        metadata=flag("Port to listen on (0: any free one).", range=integer(0, PORT_LIMIT)),
    )
    transcode: bool = field(
        default=True,
        metadata=flag("Re-encode videos a browser cannot play (MPEG-4 Part 2) to AV1 under --out."),
    )
