"""`gaze-prep view`: a sidecar's gaze, and a trained run's attention, on one rerun timeline per episode.

LeRobot users scrub datasets in rerun (`lerobot-dataset-viz`: frames, state and actions on the
`frame_index` and `timestamp` timelines). This writes the same kind of recording (`.rrd`, so it works
headless; `--spawn` opens the viewer on it) with, per episode:

- `episode_EEEEEE/task`: the instruction (text, static);
- `episode_EEEEEE/CAMERA`: the frame (JPEG), with two layers drawn over it in the same 2D view:
  `CAMERA/gaze` (the sidecar's patch distribution, the one the policy is pulled toward, mapped back
  through the sidecar's geometry onto the frame as `render` draws it) and, given a run,
  `CAMERA/attention` (the policy's attention S on the same patches); both RGBA PNGs, jet colours with
  the mass above chance as opacity, cleared on frames without valid gaze;
- `episode_EEEEEE/CAMERA/gaze_peak`: the sidecar's peak, a point;
- `episode_EEEEEE/overlap/CAMERA`: given a run, the per-frame top-k overlap (`gaze-train overlap`'s
  measure, the same function);
- `episode_EEEEEE/FEATURE/NAME` (`observation.state/x`, `action/dx`...): one scalar per dimension of every
  number feature, as lerobot's viewer plots them.
"""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from gaze_common.episodes import parse_episodes
from gaze_common.lerobot_io import LeRobotReader
from gaze_common.output import output_errors
from gaze_common.render import patches_to_frame
from gaze_common.sidecar import GazeSidecar
from gaze_prep.errors import GazePrepError

GAZE_ORDER, ATTENTION_ORDER, PEAK_ORDER = 1.0, 2.0, 3.0  # drawn over the frame (draw order 0)
MAX_ALPHA = 170  # opacity of a layer's most likely patch (of 255): the frame stays visible beneath it


@dataclass(frozen=True)
class RunAttention:
    """A run's attention and overlap on the viewed frames (`gaze_train.overlap.measure_overlap`)."""

    cameras: list[str]
    k: int
    rows: dict[int, int]  # global frame index -> row of the arrays below
    attention: np.ndarray  # [n, V, P*P]
    overlap: np.ndarray  # [n, V], NaN where the gaze is not valid


def require_rerun() -> Any:
    try:
        import rerun as rr
    except ImportError as exc:
        raise GazePrepError(
            "gaze-prep view needs rerun: install the view extra (`make install` does, or pip install -e "
            f"'.[view]' in this repository): {exc}"
        )
    return rr


def episode_entity(index: int) -> str:
    return f"episode_{index:06d}"


def layer(dist_on_frame: np.ndarray, uniform: float) -> np.ndarray:
    """A distribution drawn over a frame -> RGBA: jet colour, opacity proportional to the mass above
    `uniform` (1 / tokens), so a cell at or below chance is transparent and a flat attention shows no
    focus rather than a coloured veil; the overlay's footprint is where the mass concentrates."""
    above = np.clip(dist_on_frame - uniform, 0, None)
    peak = float(above.max())
    h = above / peak if peak > 0 else np.zeros_like(above)
    rgb = cv2.applyColorMap((h * 255).astype(np.uint8), cv2.COLORMAP_JET)[..., ::-1]
    alpha = np.round(h * MAX_ALPHA).astype(np.uint8)
    return np.concatenate([rgb, alpha[..., None]], axis=-1)


def png(rgba: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".png", cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGRA))
    assert ok
    return data.tobytes()


def jpeg(rgb: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".jpg", rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    return data.tobytes()


def run_attention(
    run: Path, dataset: Path, sidecar: Path, episodes: list[int], k: int, device: str
) -> RunAttention:
    """The run's attention S and top-k overlap on the episodes, by `gaze-train overlap`'s own function."""
    from gaze_train.overlap import measure_overlap

    result = measure_overlap(run, dataset, sidecar, k, ",".join(map(str, episodes)), device=device)
    rows = {int(index): row for row, index in enumerate(result.indices)}
    return RunAttention(list(result.cameras), k, rows, result.attention, result.overlap)


def write_recording(
    sidecar_path: Path,
    episodes: str | None,
    dataset: Path | None = None,
    run: Path | None = None,
    k: int = 10,
    out: Path | None = None,
    device: str = "cpu",
) -> Path:
    """Write the recording (default: SIDECAR/view.rrd) and return its path."""
    rr = require_rerun()
    sidecar = GazeSidecar(sidecar_path)
    dataset = Path(dataset) if dataset else sidecar.path.parent.parent
    if not (dataset / "meta" / "info.json").is_file():
        raise GazePrepError(f"{sidecar.path}: cannot find its dataset; pass --dataset DIR")
    reader = LeRobotReader.open(dataset)
    sidecar.check_dataset(reader.fingerprint())
    # all (no --episodes): the episodes the sidecar holds gaze for; named ones must all have it
    if episodes is None:
        chosen = sidecar.annotated()
    else:
        chosen = parse_episodes(episodes, [ep.index for ep in reader.episodes])
        sidecar.check_annotated(chosen)
    attention = run_attention(run, dataset, sidecar.path, chosen, k, device) if run is not None else None
    out = Path(out) if out is not None else sidecar.path / "view.rrd"
    tmp = out.with_name(f".{out.name}.tmp")
    with output_errors(out.parent, flag="--out"):  # rerun's own error would be a RuntimeError traceback
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp.touch()
    rec = rr.RecordingStream("gaze-vla", recording_id=f"{reader.root.name}-{sidecar.path.name}")
    try:
        rec.save(str(tmp))
        rec.send_blueprint(blueprint(rr, reader, sidecar, chosen, attention is not None))
        for index in chosen:
            log_episode(rr, rec, reader, sidecar, index, attention)
        rec.flush()
        rec.disconnect()
        tmp.replace(out)  # a recording appears whole, or not at all
    finally:
        tmp.unlink(missing_ok=True)
    return out


def blueprint(rr: Any, reader: LeRobotReader, sidecar: GazeSidecar, episodes: list[int], run: bool) -> Any:
    """One tab per episode: each camera with its layers, then the instruction, the overlap and the number
    features (one plot per feature, all its dimensions in it)."""
    import rerun.blueprint as rrb

    table = reader.episode_table(reader.episode(episodes[0])).column_names
    features = _numeric_features(reader, table)
    tabs = []
    for index in episodes:
        base = episode_entity(index)
        views = [rrb.Spatial2DView(origin=f"{base}/{key}", name=key) for key in sidecar.cameras]
        side: list[Any] = [rrb.TextDocumentView(origin=f"{base}/task", name="task")]
        if run:
            side.append(rrb.TimeSeriesView(origin=f"{base}/overlap", name="top-k overlap"))
        side += [rrb.TimeSeriesView(origin=f"{base}/{key}", name=key) for key in features]
        tabs.append(
            rrb.Horizontal(rrb.Vertical(*views), rrb.Vertical(*side), column_shares=[3, 2], name=base)
        )
    time = rrb.TimePanel(timeline="frame_index", fps=float(reader.fps))
    return rrb.Blueprint(rrb.Tabs(*tabs), time, collapse_panels=True)


def log_episode(
    rr: Any, rec: Any, reader: LeRobotReader, sidecar: GazeSidecar, index: int, run: RunAttention | None
) -> None:
    ep = reader.episode(index)
    base = episode_entity(index)
    rec.log(f"{base}/task", rr.TextDocument("\n".join(ep.tasks) or "(no instruction)"), static=True)
    patches, valid = sidecar.rows(slice(ep.from_index, ep.to_index))
    chance = 1.0 / sidecar.grid**2
    frames_table = sidecar.frames().slice(ep.from_index, ep.length)
    table = reader.episode_table(ep)

    def at(t: int) -> None:
        rec.set_time("frame_index", sequence=t)
        rec.set_time("timestamp", duration=t / reader.fps)

    for c, key in enumerate(sidecar.cameras):
        cam = reader.camera(key)
        entity = f"{base}/{key}"
        peaks = np.stack(
            [frames_table[f"{key}.peak_x"].to_numpy(), frames_table[f"{key}.peak_y"].to_numpy()], 1
        )
        v = run.cameras.index(key) if run is not None and key in run.cameras else None
        t = 0
        for batch in reader.iter_frames(ep, key):
            for frame in batch:
                at(t)
                rec.log(entity, rr.EncodedImage(contents=jpeg(frame), media_type="image/jpeg"))
                if valid[t, c]:
                    heat = patches_to_frame(
                        patches[t, c], sidecar.grid, (cam.height, cam.width), sidecar.geometry
                    )
                    rec.log(f"{entity}/gaze", _png_image(rr, layer(heat, chance), GAZE_ORDER))
                    if np.isfinite(peaks[t]).all():
                        point = [peaks[t, 0] * cam.width, peaks[t, 1] * cam.height]
                        rec.log(
                            f"{entity}/gaze_peak", rr.Points2D([point], radii=[2.0], draw_order=PEAK_ORDER)
                        )
                else:  # no gaze on this frame: nothing drawn, rather than the last frame's gaze
                    rec.log(f"{entity}/gaze", rr.Clear(recursive=False))
                    rec.log(f"{entity}/gaze_peak", rr.Clear(recursive=False))
                if run is not None and v is not None:
                    row = run.rows.get(ep.from_index + t)
                    if row is not None:
                        s = patches_to_frame(
                            run.attention[row, v], sidecar.grid, (cam.height, cam.width), sidecar.geometry
                        )
                        rec.log(f"{entity}/attention", _png_image(rr, layer(s, chance), ATTENTION_ORDER))
                        overlap = float(run.overlap[row, v])
                        if np.isfinite(overlap):
                            rec.log(f"{base}/overlap/{key}", rr.Scalars([overlap]))
                        else:
                            rec.log(f"{base}/overlap/{key}", rr.Clear(recursive=False))
                t += 1

    for key in _numeric_features(reader, table.column_names):
        values = np.asarray(table[key].to_pylist(), np.float64).reshape(ep.length, -1)
        names = _names(reader, key, values.shape[1])
        for t in range(ep.length):
            at(t)
            for name, value in zip(names, values[t], strict=True):
                rec.log(f"{base}/{key}/{name}", rr.Scalars([value]))


def _png_image(rr: Any, rgba: np.ndarray, order: float) -> Any:
    return rr.EncodedImage(contents=png(rgba), media_type="image/png", draw_order=order)


INDEX_COLUMNS = {"index", "episode_index", "frame_index", "timestamp", "task_index"}


def _numeric_features(reader: LeRobotReader, columns: list[str]) -> list[str]:
    """The dataset's number features (state, actions, rewards...: what lerobot's viewer plots)."""
    features = reader.meta.features if reader.meta is not None else {}
    return [
        key
        for key, feature in features.items()
        if key in columns
        and key not in INDEX_COLUMNS
        and str(feature.get("dtype", "")).startswith(("float", "int"))
    ]


def _names(reader: LeRobotReader, key: str, n: int) -> list[str]:
    """A feature's per-dimension names from the dataset's metadata (lerobot's viewer shows them), else
    its index."""
    feature = (reader.meta.features if reader.meta is not None else {}).get(key, {})
    names = feature.get("names")
    if isinstance(names, dict):  # {"motors": [...]}
        names = next(iter(names.values()), None)
    if isinstance(names, list) and len(names) == n and all(isinstance(x, str) for x in names):
        return [str(x) for x in names]
    return [str(i) for i in range(n)]


def spawn_viewer(path: Path) -> None:
    """Open rerun's viewer on the file (the `rerun` binary that rerun-sdk installs)."""
    subprocess.Popen([sys.executable, "-m", "rerun", str(path)])
