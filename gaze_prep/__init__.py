"""gaze-prep: offline gaze sidecars for LeRobot v3.0 datasets.

The pipeline is lerobot_io (decode) -> sources (heatmaps) -> aggregate (temporal window)
-> patches (token grid) -> sidecar (Zarr + Parquet + manifest). See data_specs/gaze-sidecar.md.
"""

__version__ = "0.1.0"
