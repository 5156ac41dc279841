"""Gaze sources by name. Imports are lazy so `gaze-prep --help` never loads torch."""

from __future__ import annotations

import importlib
from enum import StrEnum
from typing import TYPE_CHECKING

from gaze_prep.errors import SourceConfigError

if TYPE_CHECKING:
    from gaze_prep.sources.base import GazeSource


class SourceName(StrEnum):
    """The names `--source` takes; every one has an entry in `SOURCES`."""

    uniform = "uniform"
    center_ = "center"  # the underscore: `center` is a method of str
    saliency = "saliency"
    fixations = "fixations"
    feature = "feature"
    glc = "glc"
    kinematic = "kinematic"


# name -> "module:Class"
SOURCES: dict[SourceName, str] = {
    SourceName.uniform: "gaze_prep.sources.baselines:UniformSource",
    SourceName.center_: "gaze_prep.sources.baselines:CenterSource",
    SourceName.saliency: "gaze_prep.sources.saliency:SaliencySource",
    SourceName.fixations: "gaze_prep.sources.fixations:FixationsSource",
    SourceName.feature: "gaze_prep.sources.feature:FeatureSource",
    SourceName.glc: "gaze_prep.sources.glc.source:GLCSource",
    SourceName.kinematic: "gaze_prep.sources.kinematic:KinematicSource",
}


def source_class(name: str) -> type[GazeSource]:
    if name not in SOURCES:
        raise SourceConfigError(f"unknown gaze source {name!r} (sources: {', '.join(SOURCES)})")
    module, cls = SOURCES[SourceName(name)].split(":")
    source: type[GazeSource] = getattr(importlib.import_module(module), cls)
    return source


def build_source(name: str, options: dict[str, str] | None = None) -> GazeSource:
    return source_class(name).from_options(options or {})
