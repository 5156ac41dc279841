"""The lean VLA policy (`GazePolicy`) and its parts: views, language, fusion, action heads."""

from gaze_train.model.policy import GazePolicy

__all__ = ["GazePolicy"]
