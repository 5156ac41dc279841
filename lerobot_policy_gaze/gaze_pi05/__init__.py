"""`gaze_pi05`: lerobot's Pi0.5 with the gaze KL on its instruction-to-image attention."""
