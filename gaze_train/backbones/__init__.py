"""Gaze adapters of the policies `gaze-train fit --policy` and the lerobot plugin train (see base.py)."""
