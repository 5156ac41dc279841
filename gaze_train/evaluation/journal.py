"""The resume journal: finished episodes of a running evaluation, one JSON line each
(`eval-KEY.partial.jsonl` next to the result file, removed once the result is written).

Its first line is a header with the settings that decide the episodes' outcomes and the weights
measured; `--resume` keeps the episodes only when both are the same as now. Lines are
`EpisodeResult.to_json`, so journals written before the results were typed read as they are.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import IO, Any

from gaze_common.io import read_jsonl
from gaze_train.errors import ConfigError
from gaze_train.evaluation.results import EpisodeResult
from gaze_train.evaluation.settings import EvalSettings

Weights = dict[str, Any]  # gaze_train.checkpoint.checkpoint_identity: name, step, sha256


def journal_path(out: Path, s: EvalSettings) -> Path:
    """Where finished episodes of an evaluation are appended while it runs (removed once it is written)."""
    return out / f"eval-{s.key}.partial.jsonl"


def fingerprint(s: EvalSettings) -> dict[str, Any]:
    """The settings that decide the episodes' outcomes (a resumed run may use other worker counts, and
    render every step or on demand: the episodes are the same)."""
    settings = {k: v for k, v in asdict(s).items() if k not in ("workers", "render_every_step")}
    for key in PATHS:  # a run given as runs/x and as /abs/runs/x is one run
        if settings.get(key):
            settings[key] = str(Path(settings[key]).resolve())
    return settings


PATHS = ("checkpoint", "dataset", "video_dir")  # the settings that name a file or folder


def header(s: EvalSettings, weights: Weights | None) -> dict[str, Any]:
    return {"settings": fingerprint(s), "checkpoint_used": weights}


def _weights_text(w: Weights | None, missing: str) -> str:
    return f"{w['name']} (sha256 {w['sha256'][:12]})" if w else missing


def read_journal(path: Path, s: EvalSettings, weights: Weights | None) -> list[EpisodeResult]:
    """The finished episodes of an interrupted evaluation of the same settings and the same weights."""
    lines = read_jsonl(path)  # a last line torn by the kill is left out
    if not lines:  # killed before its header was written: nothing to keep, start again
        return []
    first = lines[0] if isinstance(lines[0], dict) else {}
    saved, now = first.get("settings"), json.loads(json.dumps(fingerprint(s)))
    if isinstance(saved, dict):  # a journal from before a setting existed ran with its default
        defaults = json.loads(json.dumps(fingerprint(EvalSettings())))
        saved = {k: saved.get(k, defaults.get(k)) for k in now} | saved
    if saved != now:
        differ = [k for k in now if not isinstance(saved, dict) or saved.get(k) != now[k]]
        which = (
            f" ({differ[0]} {saved.get(differ[0])!r}, now {now[differ[0]]!r})"
            if differ and isinstance(saved, dict)
            else ""
        )
        raise ConfigError(
            f"{path} holds episodes of an evaluation with other settings{which}; rerun those settings "
            "with --resume, or drop --resume to start again"
        )
    before = first.get("checkpoint_used")
    if before != weights:
        then = _weights_text(before, "an unrecorded checkpoint")
        now = _weights_text(weights, "no checkpoint")
        raise ConfigError(
            f"{path} holds episodes of checkpoint {then}, and {s.checkpoint} is now {now} (trained "
            "further or replaced); drop --resume to evaluate the current checkpoint from the start"
        )
    return [EpisodeResult.from_json(line) for line in lines[1:]]


class JournalWriter:
    """Appends finished episodes to the journal as they come (a new journal starts with its header)."""

    def __init__(self, path: Path, s: EvalSettings, weights: Weights | None, append: bool):
        path.parent.mkdir(parents=True, exist_ok=True)
        self.sink: IO[str] = path.open("a" if append else "w")
        if not append:
            self._line(header(s, weights))

    def _line(self, record: dict[str, Any]) -> None:
        self.sink.write(json.dumps(record) + "\n")
        self.sink.flush()  # a kill loses at most the episode being written

    def add(self, result: EpisodeResult) -> None:
        self._line(result.to_json())

    def close(self) -> None:
        self.sink.close()
