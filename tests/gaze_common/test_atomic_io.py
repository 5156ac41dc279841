"""`gaze_common.io` as a specification: a file (or folder) appears complete under its final name or not
at all, and a JSON-lines file torn by a kill reads as if its last line had never been written."""

from __future__ import annotations

import pytest

from gaze_common.errors import GazeVlaError
from gaze_common.io import atomic_path, read_jsonl, write_text_atomic


def test_an_atomic_write_replaces_the_file_and_leaves_nothing_else(tmp_path):
    path = tmp_path / "config.json"
    path.write_text("old")
    write_text_atomic(path, "new\n")
    assert path.read_text() == "new\n" and list(tmp_path.iterdir()) == [path]


@pytest.mark.parametrize("raised", [OSError(28, "No space left on device"), KeyboardInterrupt()])
def test_a_writer_that_raises_leaves_the_old_file_and_no_staged_one(tmp_path, raised):
    path = tmp_path / "config.json"
    path.write_text("old")
    with pytest.raises(type(raised)), atomic_path(path) as tmp:
        tmp.write_text("half writ")
        raise raised
    assert path.read_text() == "old" and list(tmp_path.iterdir()) == [path]


def test_a_staged_folder_is_removed_when_its_writer_raises(tmp_path):
    final = tmp_path / "step-000004"
    with pytest.raises(RuntimeError), atomic_path(final) as tmp:
        (tmp / "nested").mkdir(parents=True)
        (tmp / "nested" / "model.safetensors").write_bytes(b"half")
        raise RuntimeError("killed")
    assert list(tmp_path.iterdir()) == []


def test_the_staged_name_is_hidden_from_globs_of_the_final_names(tmp_path):
    with atomic_path(tmp_path / "step-000004") as tmp:
        tmp.mkdir()
        assert tmp.name.startswith(".") and list(tmp_path.glob("step-*")) == []
    assert [p.name for p in tmp_path.glob("step-*")] == ["step-000004"]


def test_a_torn_last_line_is_dropped(tmp_path):
    path = tmp_path / "metrics.jsonl"
    path.write_text('{"step": 1}\n\n{"step": 2}\n{"step": 3, "lo')
    assert read_jsonl(path) == [{"step": 1}, {"step": 2}]


def test_a_damaged_line_before_the_last_is_refused_naming_it(tmp_path):
    path = tmp_path / "metrics.jsonl"
    path.write_text('{"step": 1}\nnot json\n{"step": 3}\n')
    with pytest.raises(GazeVlaError) as refused:
        read_jsonl(path)
    assert str(refused.value) == (
        f"{path}: line 2 is not JSON (the file was edited or damaged); remove that line"
    )
