"""`gaze-prep render` and `view` where their output cannot be written (a file where the folder should be,
as a read-only sidecar or a full disk also fail): one line naming `--out`, no traceback, nothing left."""

from __future__ import annotations

import pytest

from tests.support.prep import cli


@pytest.fixture
def sidecar(tiny_dataset):
    cli("annotate", tiny_dataset, "--source", "center", "--patch-grid", 4, "--no-progress")
    return tiny_dataset / "gaze" / "center"


def _one_line(result) -> str:
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    return lines[0]


def test_render_where_it_cannot_write_is_one_line(sidecar, tmp_path):
    blocker = tmp_path / "blocker"
    blocker.write_text("")
    line = _one_line(cli("render", sidecar, "--episode", 1, "--out", blocker / "render", expect=None))
    assert "a file stands where a directory is expected" in line and "pass another --out" in line, line
    assert blocker.read_text() == ""


def test_view_where_it_cannot_write_is_one_line(sidecar, tmp_path):
    pytest.importorskip("rerun")
    blocker = tmp_path / "blocker"
    blocker.write_text("")
    line = _one_line(cli("view", sidecar, "--episodes", 1, "--out", blocker / "v.rrd", expect=None))
    assert "a file stands where a directory is expected" in line and "pass another --out" in line, line
    out = tmp_path / "v.rrd"
    cli("view", sidecar, "--episodes", 1, "--out", out)
    assert out.is_file() and not list(tmp_path.glob(".*.tmp"))
