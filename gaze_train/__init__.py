"""gaze-train: a lean VLA trainer with a KL(gaze || attention) regulariser, its evaluation and simulation."""

__version__ = "0.1.0"
