"""`gaze-prep collect` in a real headless Chromium: a scripted participant points along a known path while
episodes play, and the fixation table the server writes follows that path frame by frame.

The server runs as the user runs it (`gaze-prep collect` in its own process, on a free port). The pointer
moves through the DevTools protocol (real mouse events), keys through WebDriver. The participant pauses,
moves away while paused, seeks back and plays on; the server is killed with SIGKILL mid-clip and started
again; the participant resumes; a second participant records too; `annotate --source fixations` reads
the result.
"""

from __future__ import annotations

import signal
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest

from tests.gaze_prep.chromium import chromium, require_chromium
from tests.gaze_prep.collect_page import AWAY, FRONT, Path2D, Server, play_clip, sign_in, zigzag
from tests.support.datasets import TINY_LENGTHS
from tests.support.prep import cli

TOL = 0.02  # normalised: ~1.3 pixels of the 64-pixel frame

pytestmark = pytest.mark.e2e


def check_follows(rows: list[dict[str, Any]], path: Path2D, length: int) -> dict[int, int]:
    """The samples sit on the path at the frame they are keyed by. Each one is, within TOL, the path's
    point of its own frame or of an earlier one (where the test's loop last put the pointer: on 2 busy
    cores the loop can fall a frame or two behind), never of a later frame.
    Returns the samples per frame."""
    got = np.array([[r["x"], r["y"]] for r in rows])
    frames = [r["frame_index"] for r in rows]
    lags = []
    for (x, y), f in zip(got, frames, strict=True):
        on = [lag for lag in range(f + 1) if max(abs(x - path(f - lag)[0]), abs(y - path(f - lag)[1])) <= TOL]
        lags.append(on[0] if on else None)
    report = sorted(zip(frames, lags, strict=True), key=lambda s: (s[0], -1 if s[1] is None else s[1]))
    assert all(lag is not None for lag in lags), report  # on the path, and never ahead of the frame shown
    # how far behind the loop ran depends on the machine's load, not on the page: bounded loosely
    assert float(np.median([lag for lag in lags if lag is not None])) <= 2, report
    assert len(set(frames)) >= 0.8 * length, report  # nearly every frame presented was recorded
    assert np.abs(got - np.array(AWAY)).max(axis=1).min() > 0.1  # nothing recorded while paused
    counts: dict[int, int] = {}
    for f in frames:
        counts[f] = counts.get(f, 0) + 1
    return counts


def test_scripted_participants_are_recorded_along_their_path(tiny_dataset, tmp_path):
    require_chromium()
    out = tmp_path / "collected"
    alice, bob = zigzag(TINY_LENGTHS[0]), zigzag(TINY_LENGTHS[0], phase=2.0)
    alice_2 = zigzag(TINY_LENGTHS[2])
    server = Server(tiny_dataset, out)
    try:
        with chromium() as driver:
            assert sign_in(driver, server.url, "alice")["item"] == 0
            after = play_clip(driver, alice, TINY_LENGTHS[0])
            assert after["status"] == "instruction" and after["item"] == 1 and after["saved"]["done"] == [0]

            # The server dies mid-clip: the page says the clip was not saved; nothing saved is lost.
            def kill(frame: int) -> None:
                if frame >= 3 and server.proc.poll() is None:
                    server.proc.kill()
                    server.proc.wait(30)

            failed = play_clip(driver, alice_2, TINY_LENGTHS[2], when=kill)
            assert failed["status"] == "watching" and failed["error"].startswith("Not saved"), failed
            assert len(pq.read_table(out / "fixations.parquet")) > 0  # the first clip's rows, intact
            server = Server(tiny_dataset, out, port=server.port)
            done = play_clip(driver, alice_2, TINY_LENGTHS[2], retry=True, pause_at=8)
            assert done["status"] == "finished" and done["saved"]["done"] == [0, 1], done

            # Resume: alice has nothing left; bob starts at the first clip and leaves after it.
            assert sign_in(driver, server.url, "alice")["status"] == "finished"
            assert sign_in(driver, server.url, "bob")["item"] == 0
            assert play_clip(driver, bob, TINY_LENGTHS[0])["item"] == 1

            # What the page sends is checked by the server, and the reason comes back.
            answer = driver.execute_async_script(
                "const done = arguments[arguments.length - 1];"
                "fetch('/api/samples', {method: 'POST', headers: {'Content-Type': 'application/json'},"
                " body: JSON.stringify({participant: 'bob', item: 1, samples: [[1.9, 3, 0.5]]})})"
                ".then(async (r) => done([r.status, (await r.json()).error]));"
            )
            assert answer == [422, "sample 0: point (3, 0.5) is off the picture (x and y lie in [0, 1])"]
            escape = driver.execute_async_script(
                "const done = arguments[arguments.length - 1];"
                "fetch('/video/..%2F..%2Fmeta%2Finfo.json').then((r) => done(r.status));"
            )
            assert escape == 404
    except BaseException:
        server.proc.kill()
        raise
    assert server.stop(signal.SIGINT) == 0, "".join(server.output)
    assert server.wait_for("fixations:", 10)

    table = pq.read_table(out / "fixations.parquet")
    assert table.column_names[:6] == ["participant", "episode_index", "frame_index", "camera", "x", "y"]
    rows = table.to_pylist()
    by = {
        (p, e): [r for r in rows if (r["participant"], r["episode_index"]) == (p, e)]
        for p, e in {(r["participant"], r["episode_index"]) for r in rows}
    }
    assert sorted(by) == [("alice", 0), ("alice", 2), ("bob", 0)]
    assert {r["camera"] for r in rows} == {FRONT}
    check_follows(by[("alice", 0)], alice, TINY_LENGTHS[0])
    check_follows(by[("bob", 0)], bob, TINY_LENGTHS[0])
    replayed = check_follows(by[("alice", 2)], alice_2, TINY_LENGTHS[2])
    # the frames before the pause were shown twice (the seek back) and recorded twice, on the path
    assert sum(1 for n in replayed.values() if n >= 2) >= 3, replayed

    result = cli(
        "annotate",
        tiny_dataset,
        "--source",
        "fixations",
        "--fixations",
        out / "fixations.parquet",
        "--episodes",
        "0,2",
        "--cameras",
        FRONT,
        "--patch-grid",
        "4",
        "--window",
        "0",
    )
    assert "fixations: all" in result.stdout and "0 failed" in result.stdout, result.stdout
    from gaze_common.lerobot_io import LeRobotReader
    from gaze_common.sidecar import GazeSidecar

    reader = LeRobotReader.open(tiny_dataset)
    sidecar = GazeSidecar(tiny_dataset / "gaze" / "fixations")
    for episode in (0, 2):
        ep = reader.episode(episode)
        _, valid = sidecar.rows(slice(ep.from_index, ep.to_index))
        seen = {r["frame_index"] for r in rows if r["episode_index"] == episode}
        assert set(np.flatnonzero(valid[:, 0])) == seen  # a frame has gaze exactly where someone pointed
