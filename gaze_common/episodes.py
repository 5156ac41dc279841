"""`--episodes`: a selection of episodes like "0:10,15,20:", declared and parsed in one place for every
command that takes one (annotate, collect, view, sim replay)."""

from __future__ import annotations

import dataclasses
from typing import Any

from gaze_common.errors import DatasetError
from gaze_common.settings_cli import flag


def episodes_field() -> Any:
    """The dataclass field of an `--episodes` selection (None: all)."""
    return dataclasses.field(
        default=None, metadata=flag("Episodes, e.g. 0:10 or 1,4,7 or 5: (default: all).")
    )


def parse_episodes(spec: str | None, available: list[int]) -> list[int]:
    """'0:10,15,20:' -> sorted episode indices, each checked against `available`."""
    if spec is None or spec.strip() in ("", ":"):
        return sorted(available)
    if not available:
        raise DatasetError(f"--episodes {spec!r}: there are no episodes to choose from")
    have = set(available)
    chosen: set[int] = set()
    for part in spec.split(","):
        part = part.strip()
        try:
            if ":" in part:
                lo, hi = part.split(":")
                chosen.update(range(int(lo) if lo else 0, int(hi) if hi else max(available) + 1))
            else:
                chosen.add(int(part))
        except ValueError:
            raise DatasetError(f"--episodes {spec!r}: use indices and ranges like 0:10,15") from None
    missing = sorted(chosen - have)
    found = sorted(chosen & have)
    # A range may run past the last episode ("5:" , "0:100"), but it must select one: "99:100" of a
    # 4-episode dataset is refused like "99" (collect served nothing, view wrote an empty recording).
    if missing and (not found or not (":" in spec and all(m > max(available) for m in missing))):
        raise DatasetError(
            f"--episodes {spec!r}: episode(s) {missing[:5]} not in the dataset (episodes 0..{max(available)})"
        )
    return found


def format_episodes(indices: list[int]) -> str:
    """Sorted indices as `--episodes` takes them, the inverse of `parse_episodes`: [0, 1, 2, 5] -> "0:3,5"."""
    parts, start = [], None
    for i, e in enumerate(indices):
        if start is None:
            start = e
        if i + 1 == len(indices) or indices[i + 1] != e + 1:
            parts.append(str(e) if start == e else f"{start}:{e + 1}")
            start = None
    return ",".join(parts) or "none"
