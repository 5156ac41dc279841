"""`gaze_pi0`: lerobot's Pi0 with the gaze KL on its language-to-image attention."""
