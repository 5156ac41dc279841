"""The lean VLA policy (`model.policy.GazePolicy`) and its parts: views, language, fusion, action heads.

Nothing is re-exported here: each part imports the others by module, so importing `model.vision` (as the
SmolVLA adapter does) does not load the policy, its config and the backbone registry behind it.
"""
