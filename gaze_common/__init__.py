"""The layer below both stages: the sidecar reader and spec, the LeRobot reader, the token geometry and
each policy's tokens, the root of the error hierarchy and the command-line glue. It imports neither
`gaze_prep` nor `gaze_train` (tests/test_layering.py)."""
