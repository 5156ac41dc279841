"""The root of gaze-vla's user-facing errors.

`gaze_prep.errors.GazePrepError` and `gaze_train.errors.GazeTrainError` derive from `GazeVlaError`, so a
caller (or either command line) can catch one type. Anything that is not a `GazeVlaError` is a bug and
keeps its traceback.
"""


class GazeVlaError(Exception):
    """A problem with the user's input or environment, explained in one line: which file, what to do."""
