"""gaze-prep under faults: bad options and tables, re-laid datasets, locks, killed parents, bad outputs."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from gaze_common.errors import SidecarError
from gaze_common.lerobot_io import LeRobotReader, fingerprint_digest
from gaze_common.sidecar import GazeSidecar
from gaze_prep.errors import SourceConfigError
from gaze_prep.sidecar_validate import validate
from gaze_prep.sources import build_source
from tests.support.datasets import TINY_CAMERAS, TINY_LENGTHS
from tests.support.prep import arrays, cli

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
        (["--window", "-1"], "--window -1: must be an integer >= 0 (0 = no temporal window)"),
        (["--sigma", "0"], "--sigma 0.0: must be a finite number > 0 (frames)"),
        (["--heatmap-size", "-4"], "--heatmap-size -4: must be an integer >= 0 and <= 1024 (0 = not stored)"),
        (["--workers", "0"], "--workers 0: must be an integer >= 1"),
        (["--patch-grid", "0"], "--patch-grid 0: must be an integer >= 1"),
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
    assert manifest["spec_version"] == "1.3" and manifest["dataset"]["episode_ranges"][1] == [12, 19]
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


def test_a_sidecar_of_an_older_minor_spec_is_the_same_job(tiny_dataset):
    """1.3 only added an optional manifest field: re-running the job that wrote a 1.2 sidecar finds it
    done instead of asking for --overwrite (make demo re-runs its annotate commands every time)."""
    cli("annotate", tiny_dataset, "--source", "center", "--no-progress")
    path = tiny_dataset / "gaze" / "center" / "manifest.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), "spec_version": "1.2"}))
    before = path.read_text()
    cli("annotate", tiny_dataset, "--source", "center", "--no-progress")
    assert path.read_text() == before  # found complete, not rewritten
    path.write_text(json.dumps({**json.loads(before), "spec_version": "2.0"}))
    refused = cli("annotate", tiny_dataset, "--source", "center", "--no-progress", expect=2)
    assert "written by another gaze-prep (spec 2.0" in refused.stderr


# --- item 9: one writer per output ---------------------------------------------------------------------


def test_a_second_annotate_on_a_locked_output_is_refused_and_stale_work_is_cleared(tiny_dataset):
    out = tiny_dataset / "gaze" / "center"
    holder = subprocess.Popen(  # another process holding the output, as a running annotate does
        [
            sys.executable,
            "-c",
            "import sys, time\nfrom pathlib import Path\nfrom gaze_prep.output import output_lock\n"
            "with output_lock(Path(sys.argv[1])):\n    print('locked', flush=True)\n    time.sleep(600)",
            str(out),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        line = one_line(cli("annotate", tiny_dataset, "--source", "center", "--no-progress", expect=2))
        assert "another gaze-prep annotate is writing this sidecar" in line
        assert list(out.iterdir()) == []  # the refused run touched nothing
    finally:
        holder.kill()
        holder.wait()
    cli("annotate", tiny_dataset, "--source", "center", "--no-progress")
    # a run killed between publishing the manifest and removing .work/: the rerun clears it
    (out / ".work" / "episodes").mkdir(parents=True)
    assert "already complete" in cli("annotate", tiny_dataset, "--source", "center", "--no-progress").stdout
    assert not (out / ".work").exists()


# --- item 10: workers die with the main process ----------------------------------------------------------


def descendants(pid: int) -> set[int]:
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        with contextlib.suppress(OSError):
            fields = stat.read_text().rsplit(")", 1)[1].split()
            children.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    found, todo = set(), [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            found.add(child)
            todo.append(child)
    return found


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state not in ("Z", "X")


@pytest.mark.slow
def test_workers_die_when_only_the_main_process_is_killed(lingzu):
    command = [sys.executable, "-m", "gaze_prep.cli", "annotate", str(lingzu), "--source", "saliency"]
    command += ["--episodes", "0:2", "--no-progress"]
    out = lingzu / "gaze" / "saliency"
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    proc = subprocess.Popen(
        [*command, "--workers", "2"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env
    )
    deadline, workers = time.time() + 240, set()
    while time.time() < deadline and len(workers) < 2:  # wait for the two pool workers
        assert proc.poll() is None, proc.stderr.read().decode()
        workers = {p for p in descendants(proc.pid) if "spawn_main" in Path(f"/proc/{p}/cmdline").read_text()}
        time.sleep(0.05)
    time.sleep(1.0)  # let them start on their episodes
    everything = descendants(proc.pid)  # the workers, datatrove's manager, the resource tracker
    os.kill(proc.pid, signal.SIGKILL)  # the main process only, not its group
    proc.wait()
    # A worker still importing when the main process dies exits as soon as it reaches its step (it
    # finds its parent gone); on a loaded machine that can take tens of seconds.
    deadline = time.time() + 60
    while time.time() < deadline and any(alive(p) for p in everything):
        time.sleep(0.1)
    assert not [p for p in everything if alive(p)], "processes outlived the killed main process"
    cli(*command[3:])  # the same command resumes (the dead process's lock went with it)
    cli(*command[3:], "--name", "reference")
    resumed, reference = arrays(out), arrays(lingzu / "gaze" / "reference")
    assert all(np.array_equal(resumed[k], reference[k]) for k in ("patches", "valid"))


# --- item 11: output path problems -------------------------------------------------------------------


def test_a_file_where_the_output_directory_should_be_is_one_line(tiny_dataset, tmp_path):
    blocker = tmp_path / "blocker"
    blocker.write_text("not a directory")
    for output in (blocker, blocker / "sidecar"):
        line = one_line(cli("annotate", tiny_dataset, "--source", "center", "--output", output, expect=2))
        assert "a file stands where a directory is expected" in line, line
    assert blocker.read_text() == "not a directory"


@pytest.fixture
def small_mount(tmp_path):
    """A real tmpfs of 160 kB mounted for the test (needs root and mount rights, as in CI here)."""
    where = tmp_path / "mnt"
    where.mkdir()
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=160k", "tmpfs", str(where)], capture_output=True
    )
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {done.stderr.decode().strip()}")
    yield where
    subprocess.run(["umount", "-l", str(where)], check=True)


def test_read_only_and_full_disks_are_one_line_without_leftovers(tiny_dataset, small_mount):
    subprocess.run(["mount", "-o", "remount,ro", str(small_mount)], check=True)
    args = ["annotate", tiny_dataset, "--source", "center", "--heatmap-size", "64", "--no-progress"]
    line = one_line(cli(*args, "--output", small_mount / "gaze", expect=2))
    assert "read-only" in line and "pass --output to a writable directory" in line
    subprocess.run(["mount", "-o", "remount,rw", str(small_mount)], check=True)
    # 43 frames x 2 cameras of 64x64 float16 heatmaps (700 kB) do not fit in 160 kB
    line = one_line(cli(*args, "--output", small_mount / "gaze", expect=2))
    assert "No space left on device" in line and "rerun the same command to resume" in line
    assert not list(small_mount.rglob("*.tmp-*")), list(small_mount.rglob("*"))
    subprocess.run(["mount", "-o", "remount,size=8m", str(small_mount)], check=True)
    cli(*args, "--output", small_mount / "gaze")  # resumes once there is room
    assert validate(small_mount / "gaze") == []
    assert not (small_mount / "gaze" / ".work").exists()


# --- item 12: messages that say what is wrong ---------------------------------------------------------


def test_missing_episode_metadata_is_named_not_blamed_on_the_hub(tiny_dataset):
    shutil.rmtree(tiny_dataset / "meta" / "episodes")
    line = one_line(cli("annotate", tiny_dataset, "--source", "center", expect=2))
    assert "meta/episodes/" in line and "is missing" in line and "hub" not in line.lower()


def test_a_symlinked_video_inside_the_dataset_is_read(tiny_dataset, tmp_path):
    video = next((tiny_dataset / "videos" / WRIST).rglob("*.mp4"))
    elsewhere = tmp_path / "cache" / "wrist.mp4"
    elsewhere.parent.mkdir()
    video.rename(elsewhere)
    video.symlink_to(elsewhere)  # as a hub cache lays out its files
    cli("annotate", tiny_dataset, "--source", "saliency", "--cameras", WRIST, "--no-progress")
    assert validate(tiny_dataset / "gaze" / "saliency") == []


def test_a_failed_render_leaves_no_output_folder(tiny_dataset, tmp_path):
    cli("annotate", tiny_dataset, "--source", "center", "--no-progress")
    next((tiny_dataset / "videos" / FRONT).rglob("*.mp4")).write_bytes(b"\x00garbage" * 100)
    out = tmp_path / "render"
    line = one_line(cli("render", tiny_dataset / "gaze" / "center", "--episode", "1", "--out", out, expect=2))
    assert "episode 1" in line and "cannot decode" in line
    assert not out.exists()


def test_annotating_over_another_datasets_sidecar_says_so(tiny_dataset):
    cli("annotate", tiny_dataset, "--source", "center", "--no-progress")
    relay_episodes(tiny_dataset)
    line = one_line(cli("annotate", tiny_dataset, "--source", "center", "--no-progress", expect=2))
    assert "made for another dataset (or this one changed since)" in line
