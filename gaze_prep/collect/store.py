"""The page's submissions: validated, bounded, and kept so that nothing acknowledged is ever lost.

A submission is one participant's samples for one item (an episode of one camera):
`{"participant": NAME, "item": ID, "samples": [[time, x, y], ...]}`, where `time` is the presentation time
of the frame the browser showed (the video's own clock, `requestVideoFrameCallback`'s `mediaTime`) and
`x, y` is the pointer over the picture, normalised to [0, 1] (origin top-left). The server turns the time
into the frame index itself, with the item's start inside its video, which only the server knows.

Anything else is refused whole, with a message the page shows: a name that is not a plain word, an item
the plan does not have, a sample that is not three finite numbers, a point off the picture, a time
outside the episode, more samples than the episode has frames times `MAX_SAMPLES_PER_FRAME`, a body
over `MAX_BODY` bytes, an item the participant already recorded.

Layout of the output directory:
- `sessions/PARTICIPANT/episode-EEEEEE.CAMERA.parquet`: one accepted submission, written atomically
  before the page is told it was saved. These files are the record; a participant's done items are the
  files that exist (resume).
- `fixations.parquet`: all sessions merged (the table `annotate --source fixations` reads), rebuilt
  atomically after every submission and at every start, so a server killed between the two writes
  loses nothing.
- `collect.json`: the dataset it belongs to (its fingerprint); another dataset's output is refused.
"""

from __future__ import annotations

import json
import math
import re
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from gaze_common.io import atomic_path, write_text_atomic
from gaze_prep.collect.plan import CollectItem, CollectPlan, safe_name
from gaze_prep.errors import GazePrepError

PARTICIPANT = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,63}")
MAX_BODY = 4 * 1024 * 1024  # bytes of one submission (15 000 samples of three numbers fit in ~600 kB)
MAX_SAMPLES_PER_FRAME = 20  # a person who rewinds sees frames again; 20 views of every frame is plenty
FIXATIONS = "fixations.parquet"
SESSIONS = "sessions"
MANIFEST = "collect.json"
SCHEMA = pa.schema(
    [
        ("participant", pa.string()),
        ("episode_index", pa.int64()),
        ("frame_index", pa.int64()),
        ("camera", pa.string()),
        ("x", pa.float64()),
        ("y", pa.float64()),
        ("video_time", pa.float64()),  # seconds from the episode's first frame, as the browser showed it
    ]
)


class SubmissionError(GazePrepError):
    """What the page sent cannot be recorded; `status` is the HTTP status the server answers with."""

    def __init__(self, message: str, status: int = 422):
        self.status = status
        super().__init__(message)


@dataclass(frozen=True)
class Submission:
    participant: str
    item: CollectItem
    table: pa.Table  # rows in SCHEMA


def check_participant(name: object) -> str:
    if not isinstance(name, str) or not PARTICIPANT.fullmatch(name):
        raise SubmissionError(
            "participant: use 1-64 letters, digits, '-' or '_', starting with a letter or digit"
        )
    return name


def parse_submission(body: Any, plan: CollectPlan) -> Submission:
    """The page's JSON (already decoded) -> rows, or `SubmissionError` naming the first problem."""
    if not isinstance(body, dict):
        raise SubmissionError("the body must be a JSON object with participant, item and samples")
    unknown = set(body) - {"participant", "item", "samples"}
    if unknown:
        raise SubmissionError(f"unknown field(s) {', '.join(sorted(map(str, unknown)))}")
    participant = check_participant(body.get("participant"))
    item_id = body.get("item")
    item = plan.item(item_id) if isinstance(item_id, int) and not isinstance(item_id, bool) else None
    if item is None:
        raise SubmissionError(f"item {item_id!r}: no such item (the plan has {len(plan.items)})", 404)
    samples = body.get("samples")
    if not isinstance(samples, list) or not samples:
        raise SubmissionError("samples: no sample recorded (was the pointer over the video?)")
    limit = MAX_SAMPLES_PER_FRAME * item.length
    if len(samples) > limit:
        raise SubmissionError(f"samples: {len(samples)} is more than {limit} for {item.length} frames", 413)
    fps = plan.fps
    times, xs, ys = np.empty(len(samples)), np.empty(len(samples)), np.empty(len(samples))
    for n, sample in enumerate(samples):
        if (
            not isinstance(sample, list)
            or len(sample) != 3
            or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in sample)
            or not all(math.isfinite(v) for v in sample)
        ):
            raise SubmissionError(f"sample {n}: expected [time, x, y], three finite numbers")
        t, x, y = sample
        if not (0.0 <= x <= 1.0 and 0.0 <= y <= 1.0):
            raise SubmissionError(f"sample {n}: point ({x}, {y}) is off the picture (x and y lie in [0, 1])")
        times[n], xs[n], ys[n] = t, x, y
    relative = times - item.start
    frames = np.rint(relative * fps).astype(np.int64)
    bad = np.flatnonzero((frames < 0) | (frames >= item.length))
    if bad.size:
        n = int(bad[0])
        raise SubmissionError(
            f"sample {n}: time {times[n]:.3f} s is outside episode {item.episode} "
            f"({item.start:.3f} s + {item.length} frames at {fps} fps)"
        )
    table = pa.table(
        {
            "participant": pa.array([participant] * len(samples), pa.string()),
            "episode_index": pa.array(np.full(len(samples), item.episode), pa.int64()),
            "frame_index": pa.array(frames, pa.int64()),
            "camera": pa.array([item.camera] * len(samples), pa.string()),
            "x": pa.array(xs, pa.float64()),
            "y": pa.array(ys, pa.float64()),
            "video_time": pa.array(relative, pa.float64()),
        },
        schema=SCHEMA,
    )
    return Submission(participant, item, table)


class SampleStore:
    """The output directory. One writer at a time (the server holds its lock); thread-safe inside it."""

    def __init__(self, out: Path, plan: CollectPlan):
        self.out = out
        self.plan = plan
        self._lock = threading.Lock()
        self._check_manifest()
        for stale in (out / SESSIONS).glob("*/.*.tmp-*"):  # what a killed server was staging
            stale.unlink(missing_ok=True)
        self.merge()

    def _check_manifest(self) -> None:
        digest = self.plan.reader.fingerprint()["digest"]
        path = self.out / MANIFEST
        if path.is_file():
            recorded = json.loads(path.read_text()).get("dataset_fingerprint")
            if recorded != digest:
                raise GazePrepError(
                    f"{self.out}: these recordings belong to another dataset (fingerprint {recorded}); "
                    "pass another --out"
                )
            return
        self.out.mkdir(parents=True, exist_ok=True)
        manifest = {
            "dataset": str(self.plan.reader.root),
            "dataset_fingerprint": digest,
            "fps": self.plan.fps,
        }
        write_text_atomic(path, json.dumps(manifest, indent=2) + "\n")

    def session_file(self, participant: str, item: CollectItem) -> Path:
        name = f"episode-{item.episode:06d}.{safe_name(item.camera)}.parquet"
        return self.out / SESSIONS / participant / name

    def done(self, participant: str) -> list[int]:
        """The items this participant has recorded (their session files exist)."""
        return [it.id for it in self.plan.items if self.session_file(participant, it).is_file()]

    def save(self, submission: Submission) -> Path:
        """Write the submission's file (refusing a second one), then the merged table."""
        path = self.session_file(submission.participant, submission.item)
        with self._lock:
            if path.exists():
                raise SubmissionError(
                    f"{submission.participant} already recorded episode {submission.item.episode} "
                    f"({submission.item.camera}); delete {path} to record it again",
                    409,
                )
            path.parent.mkdir(parents=True, exist_ok=True)
            with atomic_path(path) as tmp:
                pq.write_table(submission.table, tmp)
            self._merge_locked()
        return path

    def merge(self) -> Path | None:
        with self._lock:
            return self._merge_locked()

    def _merge_locked(self) -> Path | None:
        files = sorted((self.out / SESSIONS).glob("*/episode-*.parquet"))
        if not files:
            return None
        table = pa.concat_tables([pq.read_table(f, schema=SCHEMA) for f in files])
        table = table.sort_by(
            [("participant", "ascending"), ("episode_index", "ascending"), ("camera", "ascending")]
        )
        out = self.out / FIXATIONS
        with atomic_path(out) as tmp:
            pq.write_table(table, tmp)
        return out
