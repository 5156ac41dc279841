"""The gaze sidecar on disk, written: staging of finished episodes and their consolidation.

`data_specs/gaze-sidecar.md` is the contract. While a job runs, every finished episode is staged as one
file under `.work/episodes/` (written to a temporary name and renamed, so a killed process leaves whole
episodes or nothing). Episodes of different lengths do not line up with Zarr chunks, so workers never
write the Zarr arrays: a single consolidation step streams the staged episodes into `gaze.zarr` chunk by
chunk, writes the Parquet tables and, last, `manifest.json`. The reader is `gaze_common.sidecar`.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from gaze_common.errors import SidecarError
from gaze_common.io import atomic_path, write_text_atomic
from gaze_common.sidecar import EPISODES, FRAMES, MANIFEST, ROWS_PER_CHUNK, WORK, ZARR, ArrayDigests

if TYPE_CHECKING:
    import zarr


# --------------------------------------------------------------------------------------------- staging
@dataclass
class EpisodeResult:
    """Everything the sidecar stores for one episode, cameras on axis 1."""

    patches: np.ndarray  # [n, C, P*P] float32
    valid: np.ndarray  # [n, C] bool
    peaks: np.ndarray  # [n, C, 2] float32 (x, y) in [0, 1], NaN where not valid
    entropy: np.ndarray  # [n, C] float32, nats
    heatmaps: np.ndarray | None = None  # [n, C, S, S] float16

    def save(self, path: Path) -> None:
        """Atomic: the file appears complete under its final name or not at all."""
        # Any: numpy's stub would read the ** as possibly filling savez's allow_pickle flag.
        arrays: dict[str, Any] = {
            "patches": self.patches,
            "valid": self.valid,
            "peaks": self.peaks,
            "entropy": self.entropy,
        }
        if self.heatmaps is not None:
            arrays["heatmaps"] = self.heatmaps
        with atomic_path(path) as tmp, open(tmp, "wb") as f:
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())

    @classmethod
    def load(cls, path: Path) -> EpisodeResult:
        with np.load(path, allow_pickle=False) as z:
            return cls(
                z["patches"],
                z["valid"],
                z["peaks"],
                z["entropy"],
                z["heatmaps"] if "heatmaps" in z.files else None,
            )


def staged_path(out: Path, episode_index: int) -> Path:
    return out / WORK / "episodes" / f"episode-{episode_index:06d}.npz"


def error_path(out: Path, episode_index: int) -> Path:
    return out / WORK / "episodes" / f"episode-{episode_index:06d}.error.txt"


# ----------------------------------------------------------------------------------------- consolidate
def consolidate(
    out: Path, manifest: dict[str, Any], uniform_rows: np.ndarray, episodes: list[dict[str, Any]]
) -> dict[str, Any]:
    """Turn the staged episodes of `out/.work` into a complete sidecar in `out`; returns the manifest
    written, which adds the arrays' `checksums` to the one given.

    Args:
        manifest: the manifest to publish (`sidecar_layout.published_manifest`); its `cameras`,
            `patches`, `heatmaps` and `dataset` describe the arrays.
        uniform_rows: `[C, P*P]` fallback rows for frames without gaze (per-camera uniform over the
            tokens that see the frame).
        episodes: every dataset episode as `{index, length, from_index, to_index, selected}`.
    """
    import zarr

    cams = [c["key"] for c in manifest["cameras"]]
    n_cams, n_tokens = uniform_rows.shape
    total = manifest["dataset"]["total_frames"]
    heat_size = (manifest["heatmaps"] or {}).get("size")
    work = out / WORK
    staged_zarr = work / ZARR
    if staged_zarr.exists():
        shutil.rmtree(staged_zarr)
    group = zarr.open_group(str(staged_zarr), mode="w", zarr_format=3)
    rows = min(ROWS_PER_CHUNK, max(total, 1))
    patches = group.create_array(
        "patches", shape=(total, n_cams, n_tokens), chunks=(rows, n_cams, n_tokens), dtype="float32"
    )
    valid = group.create_array("valid", shape=(total, n_cams), chunks=(rows, n_cams), dtype="bool")
    heat = None
    if heat_size:
        heat = group.create_array(
            "heatmaps",
            shape=(total, n_cams, heat_size, heat_size),
            chunks=(min(rows, 1024), n_cams, heat_size, heat_size),
            dtype="float16",
        )

    _check_tiling(out, episodes, total)
    frame_schema = _frames_schema(cams)
    staged_frames = work / FRAMES
    writer = pq.ParquetWriter(staged_frames, frame_schema)
    episode_rows = []
    buffer = _ChunkBuffer(patches, valid, heat, uniform_rows, heat_size)
    for ep in sorted(episodes, key=lambda e: e["from_index"]):
        n = ep["length"]
        result, status, error = None, "not_selected", ""
        if ep["selected"]:
            if staged_path(out, ep["index"]).exists():
                result, status = EpisodeResult.load(staged_path(out, ep["index"])), "ok"
            elif error_path(out, ep["index"]).exists():
                status, error = "failed", error_path(out, ep["index"]).read_text().strip()
            else:
                raise SidecarError(
                    f"{out}: episode {ep['index']} was neither staged nor failed; rerun annotate"
                )
        if result is None:
            result = EpisodeResult(
                np.broadcast_to(uniform_rows, (n, n_cams, n_tokens)),
                np.zeros((n, n_cams), bool),
                np.full((n, n_cams, 2), np.nan, np.float32),
                np.full((n, n_cams), math.log(n_tokens), np.float32),
                None,
            )
        buffer.put(ep["from_index"], result)
        columns: dict[str, Any] = {
            "index": np.arange(ep["from_index"], ep["to_index"], dtype=np.int64),
            "episode_index": np.full(n, ep["index"], np.int64),
            "frame_index": np.arange(n, dtype=np.int64),
        }
        for c, key in enumerate(cams):
            columns[f"{key}.peak_x"] = result.peaks[:, c, 0].astype(np.float32)
            columns[f"{key}.peak_y"] = result.peaks[:, c, 1].astype(np.float32)
            columns[f"{key}.entropy"] = result.entropy[:, c].astype(np.float32)
        writer.write_table(pa.table(columns, schema=frame_schema))  # one row group per episode
        episode_rows.append(
            {
                "episode_index": ep["index"],
                "length": n,
                "from_index": ep["from_index"],
                "to_index": ep["to_index"],
                "status": status,
                "error": error,
                **{
                    f"{key}.valid_fraction": float(result.valid[:, c].mean()) if n else 0.0
                    for c, key in enumerate(cams)
                },
            }
        )
    buffer.flush()
    writer.close()
    manifest = {**manifest, "checksums": buffer.digests.as_dict()}
    episode_table = pa.Table.from_pylist(sorted(episode_rows, key=lambda r: r["episode_index"]))
    pq.write_table(episode_table, work / EPISODES)

    # Publish: the old manifest goes first, the new one last, so a reader never sees a mixed state.
    # The parts were staged whole under .work/ (not as temporary siblings via atomic_path): a killed
    # consolidation leaves them there, where the rerun replaces them, and nothing stray in the sidecar.
    (out / MANIFEST).unlink(missing_ok=True)
    if (out / ZARR).exists():
        shutil.rmtree(out / ZARR)
    os.replace(staged_zarr, out / ZARR)
    os.replace(staged_frames, out / FRAMES)
    os.replace(work / EPISODES, out / EPISODES)
    write_text_atomic(out / MANIFEST, json.dumps(manifest, indent=2) + "\n")
    shutil.rmtree(work)
    return manifest


class _ChunkBuffer:
    """Collects episode rows and writes the Zarr arrays one whole chunk at a time (no read-modify-write)."""

    def __init__(
        self,
        patches: zarr.Array,
        valid: zarr.Array,
        heat: zarr.Array | None,
        uniform_rows: np.ndarray,
        heat_size: int | None,
    ):
        self.patches, self.valid, self.heat = patches, valid, heat
        self.digests = ArrayDigests(["patches", "valid"] + (["heatmaps"] if heat is not None else []))
        self.uniform_rows = uniform_rows
        self.heat_fill = 1.0 / heat_size**2 if heat_size else 0.0  # a uniform stored heatmap
        self.rows = patches.chunks[0]
        self.start = 0
        self._reset()

    def _reset(self) -> None:
        n = min(self.rows, self.patches.shape[0] - self.start)
        self.p = np.empty((n, *self.patches.shape[1:]), np.float32)
        self.v = np.zeros((n, self.valid.shape[1]), bool)
        if self.heat is not None:
            self.h = np.full((n, *self.heat.shape[1:]), self.heat_fill, np.float16)

    def put(self, from_index: int, result: EpisodeResult) -> None:
        offset = 0
        n = len(result.patches)
        while offset < n:
            at = from_index + offset - self.start
            take = min(n - offset, len(self.p) - at)
            self.p[at : at + take] = result.patches[offset : offset + take]
            self.v[at : at + take] = result.valid[offset : offset + take]
            if self.heat is not None and result.heatmaps is not None:
                self.h[at : at + take] = result.heatmaps[offset : offset + take]
            offset += take
            if at + take == len(self.p):
                self.flush()

    def flush(self) -> None:
        if len(self.p) == 0:
            return
        end = self.start + len(self.p)
        self.patches[self.start : end] = self.p
        self.valid[self.start : end] = self.v
        self.digests.update("patches", self.p)
        self.digests.update("valid", self.v)
        if self.heat is not None:
            self.heat[self.start : end] = self.h
            self.digests.update("heatmaps", self.h)
        self.start = end
        self._reset()


def _check_tiling(out: Path, episodes: list[dict[str, Any]], total: int) -> None:
    """The episodes must cover the rows 0..total-1 exactly, in order: a gap or an overlap (from metadata
    that disagrees with itself) would leave rows unwritten or overrun the arrays."""
    at = 0
    for ep in sorted(episodes, key=lambda e: e["from_index"]):
        if ep["from_index"] != at or ep["to_index"] - ep["from_index"] != ep["length"]:
            raise SidecarError(
                f"{out}: episode {ep['index']} spans rows {ep['from_index']}..{ep['to_index']} (length "
                f"{ep['length']}) where row {at} was expected next; the dataset's meta/episodes is "
                "inconsistent; fix it and rerun annotate --overwrite"
            )
        at = ep["to_index"]
    if at != total:
        raise SidecarError(
            f"{out}: the episodes hold {at} frames, the manifest says total_frames {total}; fix "
            "total_frames in the dataset's meta/info.json and rerun annotate --overwrite"
        )


def _frames_schema(cams: list[str]) -> pa.Schema:
    fields = [
        pa.field("index", pa.int64()),
        pa.field("episode_index", pa.int64()),
        pa.field("frame_index", pa.int64()),
    ]
    for key in cams:
        fields += [
            pa.field(f"{key}.peak_x", pa.float32()),
            pa.field(f"{key}.peak_y", pa.float32()),
            pa.field(f"{key}.entropy", pa.float32()),
        ]
    return pa.schema(fields)
