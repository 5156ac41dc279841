"""Errors a user can fix (bad paths, mismatched sidecars, wrong options, scenes that cannot be built).

They share gaze-prep's root (`gaze_common.errors.GazeVlaError`), so both command lines print them as one
`error:` line.
"""

from __future__ import annotations

from gaze_common.errors import GazeVlaError, SidecarMismatchError

# A sidecar that does not fit the dataset or the policy's token geometry: raised by the one check every
# trainer asks (`gaze_common.sidecar.GazeSidecar.check_fits`), under the name gaze-train has always used.
GazeMismatchError = SidecarMismatchError


class GazeTrainError(GazeVlaError):
    """Base class of gaze-train's user-facing errors."""


class ConfigError(GazeTrainError):
    """An option or config file that cannot be used."""


class RunError(GazeTrainError):
    """A run directory or checkpoint that is missing, incomplete or of another kind."""


class SimError(GazeTrainError):
    """A simulated scene, task or recording that cannot be made as asked (unknown task, missing assets)."""
