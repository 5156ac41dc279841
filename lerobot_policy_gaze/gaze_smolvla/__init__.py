"""`gaze_smolvla`: lerobot's SmolVLA with the gaze KL on its language-to-image attention."""
