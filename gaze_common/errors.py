"""The root of gaze-vla's user-facing errors.

`gaze_prep.errors.GazePrepError` and `gaze_train.errors.GazeTrainError` derive from `GazeVlaError`, so a
caller (or either command line) can catch one type. Anything that is not a `GazeVlaError` is a bug and
keeps its traceback.
"""


class GazeVlaError(Exception):
    """A problem with the user's input or environment, explained in one line: which file, what to do."""


class DatasetError(GazeVlaError):
    """The LeRobot dataset cannot be read as asked (wrong version, missing files, bad metadata)."""


class EpisodeError(DatasetError):
    """One episode cannot be processed; the job may continue past it with --skip-errors."""

    def __init__(self, episode_index: int, message: str):
        self.episode_index = episode_index
        super().__init__(f"episode {episode_index}: {message}")


class SidecarError(GazeVlaError):
    """A sidecar is missing, incomplete, invalid, or does not belong to the dataset it is used with."""


class SidecarMismatchError(SidecarError):
    """A sound sidecar that does not fit the dataset or the policy it is used with
    (`GazeSidecar.check_fits`); `gaze_train.errors.GazeMismatchError` is this class."""


def load_refusal(exc: BaseException) -> str:
    """Why `torch.load(..., weights_only=True)` refused a file, in one line, without torch's advice:
    it suggests re-running with `weights_only=False` or allow-listing the file's globals, either of which
    runs whatever code a malicious file holds. Never pass that advice on."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    for line in lines:
        if line.startswith("WeightsUnpickler error:"):  # what the file holds that is not plain data
            reason = line.removeprefix("WeightsUnpickler error:").strip().split(". ")[0].rstrip(".")
            return f"it holds more than tensors and plain containers ({reason}); it is not loaded"
    kept = [
        line
        for line in lines
        if "weights_only" not in line
        and "Weights only load failed" not in line
        and "safe_globals" not in line
    ]
    return (kept[0] if kept else type(exc).__name__)[:300]
