"""One error hierarchy for everything a user can get wrong.

Both CLIs catch the shared root (`gaze_common.errors.GazeVlaError`) and print its message as one line;
anything else is a bug and keeps its traceback. Messages say which file / episode / camera and what to do about it.
"""

from gaze_common.errors import GazeVlaError


class GazePrepError(GazeVlaError):
    """Base class: a problem with the user's input or environment, explained in one line."""


class DatasetError(GazePrepError):
    """The LeRobot dataset cannot be read as asked (wrong version, missing files, bad metadata)."""


class EpisodeError(DatasetError):
    """One episode cannot be processed; the job may continue past it with --skip-errors."""

    def __init__(self, episode_index: int, message: str):
        self.episode_index = episode_index
        super().__init__(f"episode {episode_index}: {message}")


class GazeValueError(GazePrepError):
    """A gaze source produced heatmaps that are not a distribution (negative, NaN, wrong shape)."""


class SourceConfigError(GazePrepError):
    """A gaze source was configured wrongly (unknown name, bad option, unreadable input file)."""


class SidecarError(GazePrepError):
    """A sidecar is missing, incomplete, invalid, or does not belong to the dataset it is used with."""


class SidecarMismatchError(SidecarError):
    """A sound sidecar that does not fit the dataset or the policy it is used with
    (`GazeSidecar.check_fits`); `gaze_train.errors.GazeMismatchError` is this class."""
