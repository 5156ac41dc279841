"""Tests of `gaze_train`: trainer, policies, backbones, simulation and evaluation."""
