"""`gaze-prep collect` without a browser: the plan, what the server accepts and refuses, and the store
(atomic session files, the merged table, resume). The page in a real Chromium: test_collect_browser.py."""

from __future__ import annotations

import json
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from gaze_common.errors import DatasetError
from gaze_common.lerobot_io import LeRobotReader
from gaze_prep.collect.plan import CollectPlan, build_plan, transcoded, video_codec
from gaze_prep.collect.store import (
    FIXATIONS,
    MAX_BODY,
    MAX_SAMPLES_PER_FRAME,
    SampleStore,
    SubmissionError,
    parse_submission,
)
from gaze_prep.errors import GazePrepError
from gaze_prep.sources.fixation_table import load_fixations
from tests.support.datasets import LINGZU, TINY_CAMERAS, TINY_FPS, TINY_LENGTHS, square_center

pytest.importorskip("starlette", reason="the collect extra (starlette, uvicorn) is not installed")
with warnings.catch_warnings():  # starlette 1.x asks for httpx2; httpx (installed) still works
    warnings.simplefilter("ignore", DeprecationWarning)
    from starlette.testclient import TestClient

from gaze_prep.collect.server import allowed_hosts, build_app  # noqa: E402

FRONT = "observation.images.front"
HOST = "http://127.0.0.1:8765"


@pytest.fixture(scope="module")
def reader(tiny_dataset_master) -> LeRobotReader:
    return LeRobotReader.open(tiny_dataset_master)


@pytest.fixture
def plan(reader, tmp_path) -> CollectPlan:
    return build_plan(reader, "0:3", [FRONT], tmp_path / "videos")


@pytest.fixture
def client(plan, tmp_path):
    store = SampleStore(tmp_path / "out", plan)
    with TestClient(build_app(plan, store, allowed_hosts("127.0.0.1")), base_url=HOST) as c:
        yield c


def times(plan: CollectPlan, item: int, frames: list[int]) -> list[float]:
    return [plan.items[item].start + f / plan.fps for f in frames]


def body(item: int, samples: list, participant: str = "p01") -> dict:
    return {"participant": participant, "item": item, "samples": samples}


def test_plan_items_come_from_the_metadata(plan):
    assert [(it.episode, it.camera, it.length) for it in plan.items] == [
        (e, FRONT, TINY_LENGTHS[e]) for e in range(3)
    ]
    # the four episodes share one mp4: each item starts where its episode does
    assert [it.start for it in plan.items] == pytest.approx([0.0, 1.2, 1.9])
    assert plan.items[1].task == "move the square (1)"
    public = plan.items[1].public(plan.fps)
    assert public["video"] == "/video/1" and not any(isinstance(v, Path) for v in public.values())


def test_submission_times_become_the_frames_shown(plan):
    # episode 1 starts 1.2 s into the shared file; the browser's times are file times
    t = times(plan, 1, [0, 1, 1, 6])
    sub = parse_submission(
        body(1, [[t[0], 0.1, 0.2], [t[1], 0.5, 0.5], [t[2] + 0.02, 0.6, 0.5], [t[3], 1, 0]]), plan
    )
    rows = sub.table.to_pylist()
    assert [r["frame_index"] for r in rows] == [0, 1, 1, 6]
    assert {r["episode_index"] for r in rows} == {1} and {r["camera"] for r in rows} == {FRONT}
    assert rows[0]["x"] == 0.1 and rows[0]["y"] == 0.2 and rows[0]["participant"] == "p01"


@pytest.mark.parametrize(
    ("payload", "status", "message"),
    [
        (["not", "an", "object"], 422, "JSON object"),
        ({**body(0, [[0.0, 0.5, 0.5]]), "path": "/etc/passwd"}, 422, "unknown field(s) path"),
        (body(0, [[0.0, 0.5, 0.5]], participant="../../etc"), 422, "participant"),
        (body(0, [[0.0, 0.5, 0.5]], participant=""), 422, "participant"),
        (body(0, [[0.0, 0.5, 0.5]], participant="a" * 65), 422, "participant"),
        (body(7, [[0.0, 0.5, 0.5]]), 404, "item 7: no such item"),
        (body(True, [[0.0, 0.5, 0.5]]), 404, "no such item"),  # JSON true is not item 1
        (body(0, []), 422, "no sample recorded"),
        (body(0, "lots"), 422, "no sample recorded"),
        (body(0, [[0.0, 0.5]]), 422, "sample 0: expected [time, x, y]"),
        (body(0, [[0.0, 0.5, 0.5], [0.1, "0.5", 0.5]]), 422, "sample 1: expected"),
        (body(0, [[0.0, float("nan"), 0.5]]), 422, "three finite numbers"),
        (body(0, [[0.0, 1.5, 0.5]]), 422, "sample 0: point (1.5, 0.5) is off the picture"),
        (body(0, [[0.0, 0.5, -0.01]]), 422, "off the picture"),
        (body(1, [[0.5, 0.5, 0.5]]), 422, "sample 0: time 0.500 s is outside episode 1"),
        (body(0, [[1.2, 0.5, 0.5]]), 422, "outside episode 0"),  # episode 1's first frame
    ],
)
def test_bad_submissions_are_refused_whole(plan, payload, status, message):
    with pytest.raises(SubmissionError, match=None) as caught:
        parse_submission(payload, plan)
    assert caught.value.status == status and message in str(caught.value), str(caught.value)


def test_sample_count_is_bounded(plan):
    limit = MAX_SAMPLES_PER_FRAME * plan.items[0].length
    parse_submission(body(0, [[0.0, 0.5, 0.5]] * limit), plan)
    with pytest.raises(SubmissionError, match=f"more than {limit}") as caught:
        parse_submission(body(0, [[0.0, 0.5, 0.5]] * (limit + 1)), plan)
    assert caught.value.status == 413


def test_server_serves_the_page_and_the_items_videos_only(client, plan):
    assert "Where would you look?" in client.get("/").text
    assert client.get("/assets/collect.js").headers["content-type"].startswith("text/javascript")
    assert "default-src 'self'" in client.get("/").headers["content-security-policy"]
    video = client.get("/video/1", headers={"Range": "bytes=0-99"})
    assert video.status_code == 206 and len(video.content) == 100  # seekable
    assert video.content == plan.items[1].video.read_bytes()[:100]
    for path in (
        "/video/3",  # an episode not in the plan
        "/video/-1",
        "/video/..%2F..%2Fmeta%2Finfo.json",
        "/assets/index.html",
        "/assets/..%2Fserver.py",
        "/assets/../server.py",
        "/meta/info.json",
        "/videos/observation.images.front/chunk-000/file-000.mp4",
        "/../../etc/passwd",
    ):
        response = client.get(path)
        assert response.status_code == 404, path
        assert b"ftyp" not in response.content and b"import" not in response.content, path


def test_server_refuses_other_hosts_and_origins(client):
    assert client.get("/", headers={"Host": "attacker.example:8765"}).status_code == 400
    foreign = client.post(
        "/api/samples", json=body(0, [[0.0, 0.5, 0.5]]), headers={"Origin": "http://attacker.example"}
    )
    assert foreign.status_code == 403 and "not accepted" in foreign.json()["error"]
    assert (
        client.post("/api/samples", json=body(0, [[0.0, 0.5, 0.5]]), headers={"Origin": HOST}).status_code
        == 200
    )


def test_server_refuses_bad_bodies_with_the_reason(client):
    as_form = client.post("/api/samples", content=b"participant=p01", headers={"Content-Type": "text/plain"})
    assert as_form.status_code == 415
    not_json = client.post("/api/samples", content=b"{", headers={"Content-Type": "application/json"})
    assert not_json.status_code == 400 and not_json.json() == {"error": "the body is not JSON"}
    huge = b'{"samples": [' + b"[0.0, 0.5, 0.5]," * (MAX_BODY // 15) + b"]}"
    too_big = client.post("/api/samples", content=huge, headers={"Content-Type": "application/json"})
    assert too_big.status_code == 413 and "larger than" in too_big.json()["error"]
    off = client.post("/api/samples", json=body(0, [[0.0, 2.0, 0.5]]))
    assert off.status_code == 422 and "off the picture" in off.json()["error"]
    assert client.get("/api/plan", params={"participant": "a/b"}).status_code == 422


def test_saved_clips_survive_a_restart_and_feed_the_fixations_source(plan, reader, tmp_path):
    out = tmp_path / "out"
    store = SampleStore(out, plan)
    with TestClient(build_app(plan, store, allowed_hosts("127.0.0.1")), base_url=HOST) as c:
        front = TINY_CAMERAS[FRONT]
        points = [square_center(plan.items[0].length + f, front) for f in range(TINY_LENGTHS[1])]
        samples = [
            [t, x / front[1], y / front[0]]
            for t, (x, y) in zip(times(plan, 1, list(range(7))), points, strict=True)
        ]
        saved = c.post("/api/samples", json=body(1, samples, "alice"))
        assert saved.status_code == 200 and saved.json() == {"saved": 7, "frames": 7, "done": [1]}
        again = c.post("/api/samples", json=body(1, samples, "alice"))
        assert again.status_code == 409 and "already recorded episode 1" in again.json()["error"]
        assert c.post("/api/samples", json=body(1, samples[:3], "bob")).status_code == 200
        assert c.get("/api/plan", params={"participant": "alice"}).json()["done"] == [1]
        assert c.get("/api/plan", params={"participant": "carol"}).json()["done"] == []
    session = out / "sessions" / "alice" / f"episode-000001.{FRONT}.parquet"
    assert session.is_file() and not list(out.rglob(".*.tmp-*"))
    merged = pq.read_table(out / FIXATIONS)
    assert merged.num_rows == 10 and set(merged["participant"].to_pylist()) == {"alice", "bob"}

    # a server killed between the session file and the merged table, with a file half-staged
    (out / FIXATIONS).unlink()
    stale = session.with_name(f".{session.name}.tmp-99999")
    stale.write_bytes(b"PAR1 torn")
    restarted = SampleStore(out, plan)
    assert not stale.exists() and pq.read_table(out / FIXATIONS).num_rows == 10
    assert restarted.done("alice") == [1] and restarted.done("bob") == [1]

    # the table is what --source fixations reads: every row placed, at the square's centre
    table = load_fixations(out / FIXATIONS, reader, "auto")
    assert table.normalized_input and table.total == 10 and not table.dropped
    alice = pq.read_table(session)
    got = np.stack([alice["x"].to_numpy() * front[1], alice["y"].to_numpy() * front[0]], axis=1)
    np.testing.assert_allclose(got, np.array(points), atol=1e-9)


def test_recordings_of_another_dataset_are_refused(plan, tmp_path):
    out = tmp_path / "out"
    SampleStore(out, plan)
    manifest = json.loads((out / "collect.json").read_text())
    (out / "collect.json").write_text(json.dumps({**manifest, "dataset_fingerprint": "sha256:other"}))
    with pytest.raises(GazePrepError, match="belong to another dataset"):
        SampleStore(out, plan)


def test_image_cameras_and_unplayable_codecs_are_explained(reader, tmp_path):
    with pytest.raises(DatasetError, match="no camera 'observation.images.top'"):
        build_plan(reader, None, ["observation.images.top"], tmp_path)
    if not LINGZU.is_dir():
        pytest.skip(f"the shared dataset {LINGZU} is missing")
    lingzu = LeRobotReader.open(LINGZU)
    video = LINGZU / lingzu.episodes[0].video_files["image"]
    assert video_codec(video) == "mpeg4"
    with pytest.raises(DatasetError, match="mpeg4 video does not play in a browser"):
        build_plan(lingzu, "0", None, tmp_path, transcode=False)


def test_episodes_the_dataset_lacks_are_refused_before_the_server_starts(tiny_dataset, tmp_path):
    """`--episodes 99:100` of the four-episode dataset: refused in one line as view and annotate refuse
    it (it started the server with nothing to show), nothing written; a range running past the last
    episode still selects the ones there are."""
    cmd = [sys.executable, "-m", "gaze_prep.cli", "collect", str(tiny_dataset), "--port", "0"]
    try:
        done = subprocess.run(
            [*cmd, "--episodes", "99:100"], capture_output=True, text=True, timeout=60, cwd=tmp_path
        )
    except subprocess.TimeoutExpired:
        pytest.fail("collect --episodes 99:100 served instead of refusing")
    assert done.returncode == 2, done.stdout + done.stderr
    assert done.stderr.strip().splitlines()[-1] == (  # library warnings may come before it
        "error: --episodes '99:100': episode(s) [99] not in the dataset (episodes 0..3)"
    )
    assert not (tiny_dataset / "gaze").exists()
    plan = build_plan(LeRobotReader.open(tiny_dataset), "2:100", [FRONT], tmp_path)
    assert [item.episode for item in plan.items] == [2, 3]


def test_transcoded_copy_keeps_every_frame_at_its_time(reader, tmp_path):
    """The re-encoded copy (for codecs a browser cannot play) shows frame i at i / fps."""
    import av

    path = transcoded(reader, 2, FRONT, tmp_path)
    assert video_codec(path) == "av1"
    with av.open(str(path)) as container:
        decoded = [(f.time, f.to_ndarray(format="rgb24")) for f in container.decode(video=0)]
    assert len(decoded) == TINY_LENGTHS[2]
    assert [t for t, _ in decoded] == pytest.approx([i / TINY_FPS for i in range(TINY_LENGTHS[2])])
    first = sum(TINY_LENGTHS[:2])
    for i, (_, frame) in enumerate(decoded):  # the bright square sits where the dataset drew it
        x, y = square_center(first + i, TINY_CAMERAS[FRONT])
        assert frame[int(y), int(x)].mean() > 120, i
    assert transcoded(reader, 2, FRONT, tmp_path) == path  # made once
