"""gaze-train: a lean VLA trainer with a KL(gaze || attention) regulariser (issues 5 and 6)."""

__version__ = "0.1.0"
