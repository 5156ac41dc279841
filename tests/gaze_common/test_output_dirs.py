"""`gaze_common.output` as a specification: one writer per output directory, no trace of a refused one,
and a failed write to the output as one line that says what to do."""

from __future__ import annotations

import errno

import pytest

from gaze_common.errors import GazeVlaError
from gaze_common.output import exclusive_dir, output_errors

BUSY = GazeVlaError("out: another process is writing it")


def test_a_second_writer_of_one_directory_is_refused(tmp_path):
    out = tmp_path / "out"
    with exclusive_dir(out, BUSY), pytest.raises(GazeVlaError) as refused, exclusive_dir(out, BUSY):
        pass
    assert refused.value is BUSY


def test_directories_made_for_a_writer_that_wrote_nothing_are_removed(tmp_path):
    with pytest.raises(RuntimeError), exclusive_dir(tmp_path / "a" / "b" / "out", BUSY):
        raise RuntimeError("refused before writing")
    assert list(tmp_path.iterdir()) == []


def test_a_directory_that_was_written_to_stays(tmp_path):
    with exclusive_dir(tmp_path / "out", BUSY):
        (tmp_path / "out" / "result.json").write_text("{}")
    assert (tmp_path / "out" / "result.json").is_file()


def test_a_failed_write_inside_the_output_is_one_line_with_a_fix(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "eval").write_text("a file where a folder goes")
    with pytest.raises(GazeVlaError) as refused, output_errors(out):
        (out / "eval" / "eval-x.json").write_text("{}")
    message = str(refused.value)
    assert message.startswith(f"{out}: cannot write {out / 'eval' / 'eval-x.json'} (Not a directory); ")
    assert message.endswith("a file stands where a directory is expected; move it or pass another --output")


def test_a_full_disk_is_one_line_wherever_it_happens(tmp_path):
    full = "the disk is full; free space and resume with --resume$"
    with pytest.raises(GazeVlaError, match=full), output_errors(tmp_path, again="resume with --resume"):
        raise OSError(errno.ENOSPC, "No space left on device", "/var/tmp/cache")


def test_an_error_reading_an_input_passes_through_unchanged(tmp_path):
    with pytest.raises(FileNotFoundError), output_errors(tmp_path / "out"):
        (tmp_path / "input.json").read_text()
