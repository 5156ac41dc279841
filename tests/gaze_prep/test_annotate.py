"""`gaze-prep annotate` end to end on real datasets: alignment, resume, shards, bad inputs."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pyarrow.parquet as pq
import pytest

from gaze_common.errors import SidecarError
from gaze_common.lerobot_io import LeRobotReader
from gaze_common.sidecar import GazeSidecar
from gaze_prep.sidecar_validate import validate
from tests.support.datasets import TINY_CAMERAS, TINY_LENGTHS, square_center
from tests.support.prep import annotate_fixations, arrays, cli, edit_info

FRONT, WRIST = list(TINY_CAMERAS)
N_TINY = sum(TINY_LENGTHS)


def test_sidecar_rows_follow_the_global_index(tiny_dataset, tmp_path):
    out = annotate_fixations(tiny_dataset, tmp_path, "--patch-grid", "8", "--heatmap-size", "16")
    assert validate(out, LeRobotReader.open(tiny_dataset).fingerprint()) == []
    a = arrays(out)
    assert a["patches"].shape == (N_TINY, 2, 64) and a["valid"].all()
    assert a["heatmaps"].shape == (N_TINY, 2, 16, 16) and a["heatmaps"].dtype == np.float16
    frames = pq.read_table(out / "frames.parquet").to_pandas()
    assert frames["index"].tolist() == list(range(N_TINY))
    assert frames.groupby("episode_index").size().tolist() == TINY_LENGTHS
    for i in range(N_TINY):
        for c, (key, (h, w)) in enumerate(TINY_CAMERAS.items()):
            x, y = square_center(i, (h, w), shift=7 * c)
            assert abs(frames[f"{key}.peak_x"][i] * w - x) <= 1.5, (key, i)
            assert abs(frames[f"{key}.peak_y"][i] * h - y) <= 1.5, (key, i)
            token = np.argmax(a["patches"][i, c])
            # the token holding the square's centre; either side of a token edge within half a label
            # pixel (GLC labels centre on the label pixel that holds the point)
            half = 0.5 * min(h, w) / 64
            rows = {int((y - half) / h * 8), int((y + half) / h * 8)}
            cols = {int((x - half) / w * 8), int((x + half) / w * 8)}
            assert token // 8 in rows and token % 8 in cols, (key, i)
    manifest = json.loads((out / "manifest.json").read_text())
    assert [c["key"] for c in manifest["cameras"]] == [FRONT, WRIST]
    assert manifest["source"]["inputs"]["file"].startswith("sha256:")


def test_saliency_on_the_real_dataset_with_two_workers(lingzu):
    result = cli(
        "annotate",
        lingzu,
        "--source",
        "saliency",
        "--workers",
        "2",
        "--geometry",
        "pad-center",
        "--no-progress",
    )
    out = lingzu / "gaze" / "saliency"
    assert "annotated 5 episodes (2108 frames)" in result.stdout
    assert validate(out, LeRobotReader.open(lingzu).fingerprint()) == []
    patches = arrays(out)["patches"]
    assert patches.shape == (2108, 1, 256)
    grid = patches.reshape(2108, 16, 16)
    assert np.allclose(grid[:, :2], 0) and np.allclose(grid[:, -2:], 0)  # letterbox rows get no mass
    # single-worker run gives the same arrays: shards never lose or reorder rows
    cli(
        "annotate",
        lingzu,
        "--source",
        "saliency",
        "--geometry",
        "pad-center",
        "--name",
        "one",
        "--no-progress",
    )
    assert np.array_equal(arrays(lingzu / "gaze" / "one")["patches"], patches)


def test_episode_selection_and_reader(tiny_dataset):
    cli("annotate", tiny_dataset, "--source", "center", "--episodes", "1:3", "--no-progress")
    out = tiny_dataset / "gaze" / "center"
    sidecar = GazeSidecar(out)
    sidecar.check_dataset(LeRobotReader.open(tiny_dataset).fingerprint())
    episodes = sidecar.episodes().to_pylist()
    assert [e["status"] for e in episodes] == ["not_selected", "ok", "ok", "not_selected"]
    patches, valid = sidecar.rows(np.arange(N_TINY))
    assert valid[:12].sum() == 0 and valid[12:34].all() and valid[34:].sum() == 0
    assert np.allclose(patches[:12], 1 / 256)  # uniform rows where there is no gaze
    assert patches[20, 0].max() > 3 / 256
    assert np.array_equal(sidecar.rows([20, 3])[0], patches[[20, 3]])
    assert validate(out) == []


def test_rerun_resumes_refuses_other_settings_and_overwrites(tiny_dataset):
    cli("annotate", tiny_dataset, "--source", "uniform", "--no-progress")
    again = cli("annotate", tiny_dataset, "--source", "uniform", "--no-progress")
    assert "already complete" in again.stdout
    other = cli("annotate", tiny_dataset, "--source", "uniform", "--patch-grid", "8", expect=2)
    assert "other settings" in other.stderr and "--overwrite" in other.stderr
    cli("annotate", tiny_dataset, "--source", "uniform", "--patch-grid", "8", "--overwrite", "--no-progress")
    assert arrays(tiny_dataset / "gaze" / "uniform")["patches"].shape == (N_TINY, 2, 64)


def test_dry_run_writes_nothing(tiny_dataset):
    result = cli("annotate", tiny_dataset, "--source", "saliency", "--dry-run")
    assert "dry run" in result.stdout and "observation.images.front (64x48)" in result.stdout
    assert not (tiny_dataset / "gaze").exists()


def test_mismatched_dataset_is_refused(tiny_dataset, lingzu):
    cli("annotate", tiny_dataset, "--source", "uniform", "--no-progress")
    sidecar = GazeSidecar(tiny_dataset / "gaze" / "uniform")
    with pytest.raises(SidecarError, match="does not match the dataset"):
        sidecar.check_dataset(LeRobotReader.open(lingzu).fingerprint())
    fp = LeRobotReader.open(tiny_dataset).fingerprint()
    with pytest.raises(SidecarError, match="fps differ"):
        sidecar.check_dataset({**fp, "fps": 30})
    lengths = list(fp["episode_lengths"])
    lengths[2] += 1
    with pytest.raises(SidecarError, match="episode lengths differ.*episode 2"):
        sidecar.check_dataset({**fp, "episode_lengths": lengths})
    result = cli("validate", tiny_dataset / "gaze" / "uniform", "--dataset", lingzu, expect=1)
    assert "does not match" in result.stderr


def one_line_error(result) -> str:
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    return lines[0]


def test_missing_video_stops_before_writing_or_is_skipped(lingzu):
    (lingzu / "videos/image/chunk-000/file-003.mp4").unlink()
    line = one_line_error(cli("annotate", lingzu, "--source", "uniform", expect=2))
    assert "episode 1: video file videos/image/chunk-000/file-003.mp4 is missing" in line
    assert "--skip-errors" in line
    assert not (lingzu / "gaze").exists()
    result = cli("annotate", lingzu, "--source", "uniform", "--skip-errors", "--no-progress")
    assert "1 failed" in result.stdout
    out = lingzu / "gaze" / "uniform"
    episodes = GazeSidecar(out).episodes().to_pylist()
    assert [e["status"] for e in episodes] == ["ok", "failed", "ok", "ok", "ok"]
    assert "file-003.mp4 is missing" in episodes[1]["error"]
    assert validate(out) == []


def test_unreadable_video_fails_cleanly_or_is_skipped(lingzu):
    (lingzu / "videos/image/chunk-000/file-004.mp4").write_bytes(b"\x00garbage" * 1000)
    line = one_line_error(cli("annotate", lingzu, "--source", "saliency", expect=2))
    assert "episode 2: cannot decode" in line and "file-004.mp4" in line
    assert not (lingzu / "gaze" / "saliency" / "manifest.json").exists()
    result = cli("annotate", lingzu, "--source", "saliency", "--skip-errors", "--no-progress")
    assert "4 episodes" in result.stdout and "1 failed" in result.stdout
    assert validate(lingzu / "gaze" / "saliency") == []


def test_bad_inputs_are_one_line(tiny_dataset, tmp_path):
    line = one_line_error(cli("annotate", tiny_dataset, "--cameras", "top", expect=2))
    assert "no camera 'top'" in line
    line = one_line_error(cli("annotate", tmp_path / "missing", expect=2))
    assert "no such dataset directory" in line
    edit_info(tiny_dataset, codebase_version="v2.1")
    assert "convert_dataset_v21_to_v30" in one_line_error(cli("annotate", tiny_dataset, expect=2))
    edit_info(tiny_dataset, codebase_version="v3.0")
    line = one_line_error(cli("annotate", tiny_dataset, "--episodes", "7", expect=2))
    assert "episode(s) [7] not in the dataset" in line
    line = one_line_error(
        cli("annotate", tiny_dataset, "--coverage", "floor", "--geometry", "pad-center", expect=2)
    )
    assert "--geometry stretch" in line


def test_empty_episode_is_named(lingzu):
    path = lingzu / "meta/episodes/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    lengths = table["length"].to_pylist()
    lengths[3] = 0
    pq.write_table(table.set_column(table.schema.get_field_index("length"), "length", [lengths]), path)
    line = one_line_error(cli("annotate", lingzu, "--source", "uniform", expect=2))
    assert "episode 3: has no frames" in line


@pytest.mark.slow
def test_killed_job_resumes_to_identical_arrays(lingzu, tmp_path):
    """kill -9 in the middle of a run; the same command finishes it; arrays equal an uninterrupted run."""
    gaze_prep = [
        sys.executable,
        "-m",
        "gaze_prep.cli",
        "annotate",
        str(lingzu),
        "--source",
        "saliency",
        "--no-progress",
    ]
    out = lingzu / "gaze" / "saliency"
    proc = subprocess.Popen(
        gaze_prep,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        env={**os.environ, "HF_HUB_OFFLINE": "1"},
    )
    deadline = time.time() + 240
    while time.time() < deadline and not list((out / ".work" / "episodes").glob("*.npz")):
        assert proc.poll() is None, proc.stderr.read().decode()
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    staged = list((out / ".work" / "episodes").glob("*.npz"))
    assert 1 <= len(staged) < 5, "the job should have been killed part-way"
    assert not (out / "manifest.json").exists()
    with pytest.raises(SidecarError, match="incomplete sidecar"):
        GazeSidecar(out)
    cli("annotate", lingzu, "--source", "saliency", "--no-progress")  # the same command resumes
    resumed = arrays(out)
    cli("annotate", lingzu, "--source", "saliency", "--name", "uninterrupted", "--no-progress")
    reference = arrays(lingzu / "gaze" / "uninterrupted")
    for name in ("patches", "valid"):
        assert np.array_equal(resumed[name], reference[name])
    assert not (out / ".work").exists()


def test_a_job_that_finished_nothing_leaves_no_trace(lingzu):
    # the features exist (slices of the state), but lingzu has no camera calibration: every episode fails
    slices = ["-o", "eef=state[0:3]", "-o", "gripper=state[6]"]
    line = one_line_error(cli("annotate", lingzu, "--source", "kinematic", *slices, expect=2))
    assert "episode 0: camera 'image' has no calibration" in line and "nothing was kept" in line, line
    assert not (lingzu / "gaze" / "kinematic").exists()


def test_a_feature_option_naming_no_feature_is_refused_before_the_job(lingzu):
    cases = [
        (
            "objects=o",
            "-o objects=o: meta/info.json declares no feature 'o' (numeric features: actions, state)",
        ),
        ("eef=state", "-o eef=state: 34 value(s) per frame, expected 3; pass a slice that has them"),
        ("gripper=state[40]", "-o gripper=state[40]: 'state' has 34 values per frame (indices 0 to 33)"),
    ]
    for option, expected in cases:
        args = ["-o", "eef=state[0:3]", "-o", "gripper=state[6]", "-o", option]
        line = one_line_error(cli("annotate", lingzu, "--source", "kinematic", *args, expect=2))
        assert expected in line and "episode" not in line, line  # before the job, not per episode
    assert not (lingzu / "gaze").exists()
