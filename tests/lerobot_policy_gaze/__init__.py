"""Tests of the lerobot policy plugin (`lerobot-train --policy.type=gaze_*`)."""
