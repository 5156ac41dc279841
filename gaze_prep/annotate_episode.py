"""Annotate episodes: gaze source -> temporal window -> patch grid, per camera, into what the sidecar stores."""

from __future__ import annotations

import numpy as np

from gaze_common.lerobot_io import EpisodeInfo, LeRobotReader
from gaze_common.patches import entropy, project, resample
from gaze_prep.aggregate import aggregate
from gaze_prep.settings import AnnotateSettings
from gaze_prep.sidecar_write import EpisodeResult
from gaze_prep.sources.base import CameraGaze, EpisodeContext, GazeSource, check_gaze


def annotate_episodes(
    settings: AnnotateSettings,
    reader: LeRobotReader,
    source: GazeSource,
    eps: list[EpisodeInfo],
    cameras: list[str],
) -> list[EpisodeResult]:
    """Every camera of some episodes (the source sees them all at once, so it may batch across them)."""
    s = settings
    items = [(EpisodeContext(reader, ep), reader.camera(key)) for ep in eps for key in cameras]
    gazes: list[CameraGaze] = source.predict_many(items)
    results = []
    for e, ep in enumerate(eps):
        patches, valid, peaks, ents, heats = [], [], [], [], []
        for c, key in enumerate(cameras):
            cam, gaze = reader.camera(key), gazes[e * len(cameras) + c]
            check_gaze(gaze, ep.length, f"source {source.name!r}, episode {ep.index}, camera {key!r}")
            agg, ok = aggregate(gaze.heatmaps, gaze.valid, s.window, s.weights, s.sigma)
            dist = project(agg, (cam.height, cam.width), s.grid, s.geometry, s.coverage)
            n, h, w = agg.shape
            flat = agg.reshape(n, -1).argmax(axis=1)
            peak = np.stack([(flat % w + 0.5) / w, (flat // w + 0.5) / h], axis=1).astype(np.float32)
            peak[~ok] = np.nan
            patches.append(dist)
            valid.append(ok)
            peaks.append(peak)
            ents.append(entropy(dist))
            if s.heatmap_size:
                heats.append(resample(agg, s.heatmap_size).astype(np.float16))
        results.append(
            EpisodeResult(
                patches=np.stack(patches, axis=1),
                valid=np.stack(valid, axis=1),
                peaks=np.stack(peaks, axis=1),
                entropy=np.stack(ents, axis=1),
                heatmaps=np.stack(heats, axis=1) if heats else None,
            )
        )
    return results
