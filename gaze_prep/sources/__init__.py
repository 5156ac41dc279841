"""Gaze sources by name. Imports are lazy so `gaze-prep --help` never loads torch."""

from __future__ import annotations

import importlib

from gaze_prep.errors import SourceConfigError
from gaze_prep.sources.base import GazeSource

# name -> "module:Class"
SOURCES: dict[str, str] = {
    "uniform": "gaze_prep.sources.baselines:UniformSource",
    "center": "gaze_prep.sources.baselines:CenterSource",
    "saliency": "gaze_prep.sources.saliency:SaliencySource",
    "fixations": "gaze_prep.sources.fixations:FixationsSource",
    "feature": "gaze_prep.sources.feature:FeatureSource",
    "glc": "gaze_prep.sources.glc.source:GLCSource",
    "kinematic": "gaze_prep.sources.kinematic:KinematicSource",
}


def source_class(name: str) -> type[GazeSource]:
    if name not in SOURCES:
        raise SourceConfigError(f"unknown gaze source {name!r} (sources: {', '.join(SOURCES)})")
    module, cls = SOURCES[name].split(":")
    return getattr(importlib.import_module(module), cls)


def build_source(name: str, options: dict[str, str] | None = None) -> GazeSource:
    return source_class(name).from_options(options or {})
