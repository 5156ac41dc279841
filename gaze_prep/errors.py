"""One error hierarchy for everything a user can get wrong.

Both CLIs catch the shared root (`gaze_common.errors.GazeVlaError`) and print its message as one line;
anything else is a bug and keeps its traceback. Messages say which file / episode / camera and what to do about it.
"""

from gaze_common.errors import GazeVlaError


class GazePrepError(GazeVlaError):
    """Base class: a problem with the user's input or environment, explained in one line."""


class GazeValueError(GazePrepError):
    """A gaze source produced heatmaps that are not a distribution (negative, NaN, wrong shape)."""


class SourceConfigError(GazePrepError):
    """A gaze source was configured wrongly (unknown name, bad option, unreadable input file)."""
