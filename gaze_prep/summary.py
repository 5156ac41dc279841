"""`gaze-prep inspect`: what is in a sidecar, per camera, at a glance."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
from rich.table import Table

from gaze_common.sidecar import GazeSidecar


def camera_stats(sidecar: GazeSidecar) -> list[dict[str, float | str]]:
    """Per camera: valid fraction, mean normalised entropy, peak spread (std of x and y in [0, 1])."""
    frames = sidecar.frames()
    _, valid = sidecar.rows(slice(None))
    max_entropy = math.log(sidecar.grid**2)
    stats: list[dict[str, float | str]] = []
    for c, key in enumerate(sidecar.cameras):
        ok = valid[:, c]
        ent = frames[f"{key}.entropy"].to_numpy()
        px = frames[f"{key}.peak_x"].to_numpy()[ok]
        py = frames[f"{key}.peak_y"].to_numpy()[ok]
        stats.append(
            {
                "camera": key,
                "coverage": float(ok.mean()) if len(ok) else 0.0,
                "entropy": float(ent[ok].mean() / max_entropy)
                if ok.any() and max_entropy > 0
                else float("nan"),
                "peak_std_x": float(np.std(px)) if len(px) else float("nan"),
                "peak_std_y": float(np.std(py)) if len(py) else float("nan"),
            }
        )
    return stats


def summary_table(path: Path) -> Table:
    sidecar = GazeSidecar(path)
    m = sidecar.manifest
    episodes = sidecar.episodes()
    counts = {
        s: int(pc.sum(pc.equal(episodes["status"], s)).as_py() or 0) for s in ("ok", "failed", "not_selected")
    }
    title = (
        f"{path}  source={m['source']['name']}  grid={sidecar.grid}x{sidecar.grid} {sidecar.geometry}  "
        f"window T={m['window']['size']} {m['window']['weights']}  frames={len(sidecar)}  episodes ok="
        f"{counts['ok']} failed={counts['failed']} not selected={counts['not_selected']}"
    )
    table = Table(title=title, title_justify="left")
    for column in ("camera", "coverage", "entropy / log(P²)", "peak spread x", "peak spread y"):
        table.add_column(column, justify="left" if column == "camera" else "right")
    for s in camera_stats(sidecar):
        table.add_row(
            str(s["camera"]),
            f"{s['coverage']:.1%}",
            f"{s['entropy']:.3f}",
            f"{s['peak_std_x']:.3f}",
            f"{s['peak_std_y']:.3f}",
        )
    return table
