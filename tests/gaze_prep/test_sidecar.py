"""The sidecar contract: schema, validation catching real breakage, inspect and render."""

from __future__ import annotations

import json

import cv2
import zarr

from gaze_common.sidecar import GazeSidecar
from gaze_prep.sidecar_validate import manifest_schema, validate
from tests.support.datasets import TINY_LENGTHS
from tests.support.prep import cli

N_TINY = sum(TINY_LENGTHS)


def annotated(dataset, *extra: str):
    cli("annotate", dataset, "--source", "center", "--no-progress", *extra)
    return dataset / "gaze" / "center"


def test_schema_file_is_the_spec_one():
    from pathlib import Path

    spec = Path(__file__).resolve().parents[2] / "data_specs" / "manifest.schema.json"
    assert manifest_schema() == json.loads(spec.read_text())


def test_validate_catches_broken_sidecars(tiny_dataset):
    out = annotated(tiny_dataset)
    assert validate(out) == []
    assert "valid:" in cli("validate", out).stdout

    group = zarr.open_group(str(out / "gaze.zarr"), mode="r+")
    row = group["patches"][5]
    group["patches"][5] = row * 2
    problems = validate(out)
    assert any("row 5" in p and "not a distribution" in p for p in problems)
    group["patches"][5] = row
    assert validate(out) == []

    manifest = json.loads((out / "manifest.json").read_text())
    (out / "manifest.json").write_text(
        json.dumps({**manifest, "window": {"size": 2, "weights": "median", "sigma": 1.0}})
    )
    assert any("window/weights" in p for p in validate(out))
    (out / "manifest.json").write_text(json.dumps({**manifest, "spec_version": "2.0"}))
    assert any("spec version 2.0" in p for p in validate(out))
    (out / "manifest.json").unlink()
    result = cli("validate", out, expect=1)
    assert "no manifest.json" in result.stderr


def test_inspect_summarises_per_camera(tiny_dataset):
    out = annotated(tiny_dataset, "--episodes", "0:2")
    text = cli("inspect", out).stdout
    assert "observation.images.front" in text and "observation.images.wrist" in text
    assert "ok=2" in text and "not selected=2" in text
    from gaze_prep.summary import camera_stats

    stats = camera_stats(GazeSidecar(out))
    assert stats[0]["coverage"] == (12 + 7) / N_TINY
    assert 0 < stats[0]["entropy"] < 1 and stats[0]["peak_std_x"] == 0  # a fixed centre bias


def test_render_draws_gaze_over_frames(tiny_dataset):
    out = annotated(tiny_dataset)
    result = cli("render", out, "--episode", "2", "--frames", "4", "--mp4")
    png = out / "render" / "episode-000002.png"
    assert f"wrote {png}" in result.stdout
    image = cv2.imread(str(png))
    assert image.shape[1] == 4 * 256  # four frames across, one row per camera
    assert image.shape[0] == round(256 * 48 / 64) + 256
    assert (out / "render" / "episode-000002-observation.images.front.mp4").stat().st_size > 0
    # the overlay is hot in the middle (centre bias) and cool at the corners
    tile = image[:192, :256].astype(int)
    assert tile[96, 128, 2] > tile[5, 5, 2]
