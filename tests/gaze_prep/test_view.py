"""`gaze-prep view`: the recording, read back with rerun's own reader (`rerun.chunk.RrdReader`), holds
every frame of the episode with the sidecar's gaze, a run's attention and overlap, the instruction, state
and actions; and a marker gaze is drawn exactly where `canvas_box` puts its patch on the frame."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from gaze_common.patches import canvas_box
from tests.support.datasets import TINY_CAMERAS, TINY_LENGTHS
from tests.support.prep import cli

rr = pytest.importorskip("rerun", reason="rerun-sdk is not installed (the view extra; make install)")

FRONT, WRIST = "observation.images.front", "observation.images.wrist"
GRID = 4
MARKERS = {FRONT: (40.0, 20.0), WRIST: (10.0, 20.0)}  # pixel (x, y): inside one patch each
MISSING = 5  # episode 0's frame without a fixation: no gaze to draw

pytestmark = pytest.mark.slow  # annotate + a 4-step fit + the recording: ~25 s of CPU


@pytest.fixture(scope="module")
def viewed(tiny_dataset_master, tmp_path_factory) -> dict[str, Any]:
    """A marker sidecar (pad-center, 4 x 4) of a copy of the tiny dataset, a 4-step run on it, and the
    recording of episodes 0 and 2 with the run."""
    import shutil

    from gaze_train.trainer import fit
    from tests.support.train import tiny_fit

    root = tmp_path_factory.mktemp("view")
    dataset = root / "tiny"
    shutil.copytree(tiny_dataset_master, dataset)
    rows = [
        {"episode_index": ep, "frame_index": t, "camera": key, "x": x, "y": y}
        for ep, length in enumerate(TINY_LENGTHS)
        for t in range(length)
        for key, (x, y) in MARKERS.items()
        if (ep, t) != (0, MISSING)
    ]
    pq.write_table(pa.Table.from_pylist(rows), root / "marker.parquet")
    # kernel 1: the label is one pixel of GLC's 64-pixel map, so the whole mass is in the marker's patch
    cli("annotate", dataset, "--source", "fixations", "--fixations", root / "marker.parquet", "--window", "0",
        "--patch-grid", GRID, "--geometry", "pad-center", "-o", "kernel=1", "--no-progress")  # fmt: skip
    sidecar = dataset / "gaze" / "fixations"
    run = fit(
        tiny_fit(dataset, root / "run", str(sidecar), steps=4, log_every=2, eval_every=4, save_every=4,
                 policy={"geometry": "pad-center"}),
        progress=False,
    )  # fmt: skip
    out = root / "view.rrd"
    result = cli("view", sidecar, "--episodes", "0,2", "--run", run, "--k", 2, "--out", out)
    return {"out": out, "stdout": result.stdout, "sidecar": sidecar, "dataset": dataset}


def read_back(path: Path) -> dict[str, dict[str, Any]]:
    """entity -> {"static": [record batches], "frames": {frame_index: row dict}} from rerun's reader."""
    entities: dict[str, dict[str, Any]] = {}
    for chunk in rr.chunk.RrdReader(path).stream():
        batch = chunk.to_record_batch().to_pylist()
        entry = entities.setdefault(chunk.entity_path, {"static": [], "frames": {}})
        for row in batch:
            if chunk.is_static:
                entry["static"].append(row)
            else:
                entry["frames"].setdefault(row["frame_index"], []).append(row)
    return entities


def decode(row: dict[str, Any]) -> np.ndarray:
    image = cv2.imdecode(np.frombuffer(bytes(row["EncodedImage:blob"][0]), np.uint8), cv2.IMREAD_UNCHANGED)
    return cv2.cvtColor(image, cv2.COLOR_BGRA2RGBA if image.shape[-1] == 4 else cv2.COLOR_BGR2RGB)


def test_recording_has_every_frame_with_gaze_attention_and_overlap(viewed):
    entities = read_back(viewed["out"])
    assert f"wrote {viewed['out']}" in viewed["stdout"]
    for ep in (0, 2):
        base = f"/episode_{ep:06d}"
        frames = set(range(TINY_LENGTHS[ep]))
        assert entities[f"{base}/task"]["static"][0]["TextDocument:text"] == [f"move the square ({ep % 2})"]
        for key in MARKERS:
            assert set(entities[f"{base}/{key}"]["frames"]) == frames
            assert set(entities[f"{base}/{key}/attention"]["frames"]) == frames
            gaze = entities[f"{base}/{key}/gaze"]["frames"]
            assert set(gaze) == frames
            cleared = {t for t, rows in gaze.items() if rows[-1].get("EncodedImage:blob") is None}
            assert cleared == ({MISSING} if ep == 0 else set())  # no gaze there: drawn as nothing
            overlap = entities[f"{base}/overlap/{key}"]["frames"]
            assert set(overlap) == frames
            values = [rows[-1].get("Scalars:scalars") for t, rows in sorted(overlap.items())]
            measured = [v[0] for v in values if v]
            assert len(measured) == len(frames) - (ep == 0) and all(0 <= v <= 1 for v in measured)
        for name in ("observation.state/x", "observation.state/y", "action/dx", "action/dy"):
            assert set(entities[f"{base}/{name}"]["frames"]) == frames, name
    assert not any(e.startswith("/episode_000001") for e in entities)  # only the episodes asked for


def test_marker_gaze_is_drawn_where_canvas_box_puts_its_patch(viewed):
    entities = read_back(viewed["out"])
    for key, (x, y) in MARKERS.items():
        h, w = TINY_CAMERAS[key]
        side = max(h, w)
        box = canvas_box((h, w), side, "pad-center")
        cell = side / GRID
        # the marker's patch on the square canvas, then back into frame pixels through the box
        row, col = int((y + box.top) // cell), int((x + box.left) // cell)
        top, bottom = math.ceil(row * cell) - box.top, math.ceil((row + 1) * cell) - box.top
        left, right = math.ceil(col * cell) - box.left, math.ceil((col + 1) * cell) - box.left
        expected = np.zeros((h, w), bool)
        expected[max(top, 0) : min(bottom, h), max(left, 0) : min(right, w)] = True
        rows = entities[f"/episode_000002/{key}/gaze"]["frames"][3]
        overlay = decode(rows[-1])
        assert overlay.shape == (h, w, 4)
        np.testing.assert_array_equal(overlay[..., 3] > 0, expected, err_msg=key)
        frame = decode(entities[f"/episode_000002/{key}"]["frames"][3][-1])
        assert frame.shape == (h, w, 3)
        peak = entities[f"/episode_000002/{key}/gaze_peak"]["frames"][3][-1]["Points2D:positions"][0]
        assert expected[int(peak[1]), int(peak[0])]  # the peak sits in the lit patch
