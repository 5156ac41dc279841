"""Tests of `gaze_prep`: the offline gaze stage."""
