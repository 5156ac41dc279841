"""`gaze-prep render` and `view` where their output cannot be written (a file where the folder should be,
as a read-only sidecar or a full disk also fail): one line naming `--out`, no traceback, nothing left;
and `validate` / `inspect` of a sidecar whose Parquet tables are damaged: one line, no traceback."""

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


@pytest.mark.parametrize("table", ["frames.parquet", "episodes.parquet"])
def test_a_damaged_sidecar_table_is_one_line_in_validate_and_inspect(sidecar, tiny_dataset, table):
    data = (sidecar / table).read_bytes()
    (sidecar / table).write_bytes(data[:100])  # truncated: no Parquet footer
    result = cli("validate", sidecar, "--dataset", tiny_dataset, expect=1)
    assert f"invalid: {sidecar / table}: cannot be read" in result.output and "Traceback" not in result.output
    line = _one_line(cli("inspect", sidecar, expect=None))
    assert f"{sidecar / table}: cannot be read" in line and "annotate --overwrite" in line, line
