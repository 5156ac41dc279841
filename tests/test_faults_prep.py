"""gaze-prep under faults: bad options and tables, re-laid datasets, locks, killed parents, bad outputs."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from conftest import TINY_CAMERAS, TINY_LENGTHS
from helpers import arrays, cli

from gaze_prep.errors import SidecarError, SourceConfigError
from gaze_prep.lerobot_io import LeRobotReader, fingerprint_digest
from gaze_prep.sidecar import GazeSidecar, validate
from gaze_prep.sources import build_source

FRONT, WRIST = list(TINY_CAMERAS)


def one_line(result) -> str:
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    return lines[0]


# --- item 6: every option is range-checked before any work ---------------------------------------------


@pytest.mark.parametrize(
    "args, expected",
    [
        (["--source", "center", "-o", "sigma=0"], "--option sigma=0.0 must be > 0"),
        (["--source", "center", "-o", "sigma=-0.2"], "--option sigma=-0.2 must be > 0"),
        (["--source", "center", "-o", "sigma=nan"], "--option sigma=nan must be > 0"),
        (["--source", "saliency", "-o", "blur=0"], "--option blur=0.0 must be > 0"),
        (["--source", "kinematic", "-o", "lookahead=-1"], "--option lookahead=-1.0 must be >= 0"),
        (["--source", "glc", "-o", "checkpoint=x.pyth", "-o", "passes=0"], "--option passes=0 must be >= 1"),
        (
            ["--source", "fixations", "--fixations", "f.csv", "-o", "kernel=0"],
            "--option kernel=0 must be >= 1",
        ),
        (["--window", "-1"], "--window -1: must be >= 0"),
        (["--sigma", "0"], "--sigma 0.0: must be > 0"),
        (["--heatmap-size", "-4"], "--heatmap-size -4: must be 0"),
        (["--workers", "0"], "--workers 0: must be >= 1"),
        (["--patch-grid", "0"], "--patch-grid 0: must be >= 1"),
        (["--patch-grid", "40"], "camera observation.images.wrist is 32x32"),
    ],
)
def test_out_of_range_options_are_one_line_and_write_nothing(tiny_dataset, args, expected):
    line = one_line(cli("annotate", tiny_dataset, "--source", "center", *args, "--no-progress", expect=2))
    assert expected in line, line
    assert not (tiny_dataset / "gaze").exists()


def test_a_corrected_rerun_after_a_refused_option_just_works(tiny_dataset):
    cli("annotate", tiny_dataset, "--source", "center", "-o", "sigma=0", "--no-progress", expect=2)
    cli("annotate", tiny_dataset, "--source", "center", "-o", "sigma=0.2", "--no-progress")
    assert arrays(tiny_dataset / "gaze" / "center")["valid"].all()


# --- item 5: fixation tables with bad rows ----------------------------------------------------------------


def write_csv(path, text: str):
    path.write_text(text)
    return path


def test_fixations_auto_units_survive_a_nan_row(tiny_dataset, tmp_path):
    reader = LeRobotReader.open(tiny_dataset)
    table = write_csv(
        tmp_path / "fix.csv",
        "episode_index,frame_index,camera,x,y\n"
        f"0,3,{FRONT},0.75,0.25\n"
        f"0,4,{FRONT},,0.5\n"  # a missing x: NaN
        f"0,5,{FRONT},abc,0.5\n"  # not a number
        f"0,6,{FRONT},1.5,0.5\n"  # normalised but outside the frame
        f"9,0,{FRONT},0.5,0.5\n"  # no episode 9
        f"1,50,{FRONT},0.5,0.5\n",  # episode 1 has 7 frames
    )
    source = build_source("fixations", {"file": str(table)})
    source.prepare(reader, [FRONT])
    assert source.normalized_input  # one NaN row no longer makes every row pixels
    (note,) = source.notes()
    assert "1 of 6 rows used" in note
    assert "2 with missing or non-numeric x/y" in note and "1 outside the frame" in note
    assert "1 of episodes the dataset does not have" in note and "1 with a frame_index outside" in note
    from gaze_prep.sources.base import EpisodeContext

    gaze = source.predict(EpisodeContext(reader, reader.episode(0)), reader.camera(FRONT))
    assert gaze.valid.tolist() == [t == 3 for t in range(TINY_LENGTHS[0])]
    row, col = np.unravel_index(np.argmax(gaze.heatmaps[3]), gaze.heatmaps[3].shape)
    h, w = gaze.heatmaps[3].shape
    assert abs((col + 0.5) / w - 0.75) < 0.05 and abs((row + 0.5) / h - 0.25) < 0.05  # not the corner
    # the plan prints the counts
    result = cli("annotate", tiny_dataset, "--source", "fixations", "--fixations", table, "--dry-run")
    assert "1 of 6 rows used" in result.stdout


def test_fixation_tables_with_nothing_usable_are_refused(tiny_dataset, tmp_path):
    reader = LeRobotReader.open(tiny_dataset)
    empty = write_csv(tmp_path / "empty.csv", "episode_index,frame_index,camera,x,y\n")
    with pytest.raises(SourceConfigError, match="has no rows"):
        build_source("fixations", {"file": str(empty)}).prepare(reader, [FRONT])
    bad = write_csv(tmp_path / "bad.csv", f"episode_index,frame_index,camera,x,y\n0,1,{FRONT},left,top\n")
    line = one_line(cli("annotate", tiny_dataset, "--source", "fixations", "--fixations", bad, expect=2))
    assert "no usable fixation in 1 rows (1 with missing or non-numeric x/y)" in line
    assert not (tiny_dataset / "gaze").exists()


# --- item 8: the fingerprint holds each episode's index range --------------------------------------------


def relay_episodes(dataset) -> None:
    """Swap where episodes 0 and 1 sit in the global index, keeping every length (and total)."""
    path = dataset / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    table = pq.read_table(path)
    lengths = table["length"].to_pylist()
    starts = [lengths[1], 0, *table["dataset_from_index"].to_pylist()[2:]]
    ends = [s + n for s, n in zip(starts, lengths, strict=True)]
    for name, values in (("dataset_from_index", starts), ("dataset_to_index", ends)):
        i = table.schema.get_field_index(name)
        table = table.set_column(i, name, pa.array(values, table.schema.field(name).type))
    pq.write_table(table, path)


def test_relaid_episodes_are_refused_also_for_1_0_sidecars(tiny_dataset):
    cli("annotate", tiny_dataset, "--source", "center", "--no-progress")
    out = tiny_dataset / "gaze" / "center"
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["spec_version"] == "1.1" and manifest["dataset"]["episode_ranges"][1] == [12, 19]
    # the same sidecar as a 1.0 writer made it: no ranges in the manifest or its digest
    old = {**manifest, "spec_version": "1.0", "dataset": dict(manifest["dataset"])}
    del old["dataset"]["episode_ranges"]
    old["dataset"]["digest"] = fingerprint_digest(old["dataset"])
    legacy = tiny_dataset / "gaze" / "legacy"
    legacy.mkdir()
    for name in ("gaze.zarr", "frames.parquet", "episodes.parquet"):
        src = out / name
        (legacy / name).symlink_to(src, target_is_directory=src.is_dir())
    (legacy / "manifest.json").write_text(json.dumps(old))
    fingerprint = LeRobotReader.open(tiny_dataset).fingerprint()
    GazeSidecar(out).check_dataset(fingerprint)
    GazeSidecar(legacy).check_dataset(fingerprint)  # 1.0 sidecars keep working
    assert validate(legacy, fingerprint) == []

    relay_episodes(tiny_dataset)
    fingerprint = LeRobotReader.open(tiny_dataset).fingerprint()
    for sidecar in (out, legacy):
        with pytest.raises(SidecarError, match=r"episode index ranges differ \(episode 0: sidecar \[0, 12\]"):
            GazeSidecar(sidecar).check_dataset(fingerprint)
    result = cli("validate", out, "--dataset", tiny_dataset, expect=1)
    assert "episode index ranges differ" in result.stderr and "made for another dataset" in result.stderr
