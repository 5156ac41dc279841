"""Errors a user can fix (bad paths, mismatched sidecars, wrong options).

They subclass gaze-prep's base error so that both command lines print them as one `error:` line.
"""

from __future__ import annotations

from gaze_prep.errors import GazePrepError


class GazeTrainError(GazePrepError):
    """Base class of gaze-train's user-facing errors."""


class ConfigError(GazeTrainError):
    """An option or config file that cannot be used."""


class GazeMismatchError(GazeTrainError):
    """A sidecar that does not fit the dataset or the policy's token geometry."""


class RunError(GazeTrainError):
    """A run directory or checkpoint that is missing, incomplete or of another kind."""
