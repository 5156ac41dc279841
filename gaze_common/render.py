"""`gaze-prep render`: the sidecar's gaze drawn over the episode's frames, for a person to look at.

It draws what the policy will be pulled toward: the P x P patch distribution mapped back through the
token geometry onto the frame (or the stored aggregated heatmap, when the sidecar has one).
"""

from __future__ import annotations

import contextlib
import errno
from pathlib import Path

import cv2
import numpy as np

from gaze_common.errors import DatasetError
from gaze_common.lerobot_io import LeRobotReader
from gaze_common.output import output_errors
from gaze_common.patches import Geometry, canvas_box
from gaze_common.sidecar import GazeSidecar


def patches_to_frame(
    dist: np.ndarray, grid: int, frame_hw: tuple[int, int], geometry: Geometry | str
) -> np.ndarray:
    """A P*P distribution drawn as an image over the frame it came from (inverse of the geometry)."""
    fh, fw = frame_hw
    cells = dist.reshape(grid, grid)
    if Geometry(geometry) is Geometry.stretch:
        return cv2.resize(cells, (fw, fh), interpolation=cv2.INTER_NEAREST)
    side = max(fh, fw)  # the canvas in frame pixels, as `project` uses it
    canvas = cv2.resize(cells, (side, side), interpolation=cv2.INTER_NEAREST)
    box = canvas_box((fh, fw), side, geometry)
    return canvas[box.top : box.top + box.height, box.left : box.left + box.width]


def overlay(frame: np.ndarray, heat: np.ndarray, peak: tuple[float, float] | None) -> np.ndarray:
    """Jet-coloured heat blended over an RGB frame, with the peak marked."""
    h = heat / heat.max() if heat.max() > 0 else heat
    colour = cv2.applyColorMap((h * 255).astype(np.uint8), cv2.COLORMAP_JET)[..., ::-1]
    out = (0.55 * frame + 0.45 * colour).astype(np.uint8)
    if peak is not None and np.isfinite(peak).all():
        x, y = int(peak[0] * frame.shape[1]), int(peak[1] * frame.shape[0])
        cv2.drawMarker(out, (x, y), (255, 255, 255), cv2.MARKER_CROSS, max(6, frame.shape[1] // 20), 2)
    return out


def render_episode(
    sidecar_path: Path,
    episode: int,
    dataset: Path | None,
    out: Path | None,
    n_frames: int = 8,
    mp4: bool = False,
) -> list[Path]:
    sidecar = GazeSidecar(sidecar_path)
    dataset = dataset or sidecar.path.parent.parent
    if not (Path(dataset) / "meta" / "info.json").is_file():
        raise DatasetError(f"{sidecar.path}: cannot find its dataset; pass --dataset DIR")
    reader = LeRobotReader.open(dataset)
    sidecar.check_dataset(reader.fingerprint())
    ep = reader.episode(episode)
    sidecar.check_annotated([episode])
    out = Path(out) if out else sidecar.path / "render"
    patches, valid = sidecar.rows(slice(ep.from_index, ep.to_index))
    heatmaps = sidecar.heatmaps(slice(ep.from_index, ep.to_index))
    table = sidecar.frames().slice(ep.from_index, ep.length)
    picks = np.unique(np.linspace(0, ep.length - 1, n_frames).round().astype(int))
    rows, videos = [], {}
    for c, key in enumerate(sidecar.cameras):
        cam = reader.camera(key)
        peaks = np.stack([table[f"{key}.peak_x"].to_numpy(), table[f"{key}.peak_y"].to_numpy()], axis=1)
        tiles, frames_all, t = [], [], 0
        for batch in reader.iter_frames(ep, key):
            for frame in batch:
                if heatmaps is not None:
                    heat = cv2.resize(heatmaps[t, c].astype(np.float32), (cam.width, cam.height))
                else:
                    heat = patches_to_frame(
                        patches[t, c], sidecar.grid, (cam.height, cam.width), sidecar.geometry
                    )
                # frames without gaze (valid = false) are shown as they are, not under a flat overlay
                drawn = overlay(frame, heat, tuple(peaks[t])) if valid[t, c] else frame.copy()
                if t in picks:
                    tiles.append(cv2.resize(drawn, (256, round(256 * cam.height / cam.width))))
                if mp4:
                    frames_all.append(drawn)
                t += 1
        rows.append(np.concatenate(tiles, axis=1))
        videos[key] = frames_all
    width = max(r.shape[1] for r in rows)
    grid = np.concatenate([np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0))) for r in rows], axis=0)
    # The folder is made only now that every frame was drawn: a failed render leaves nothing behind.
    created = not out.exists()
    with output_errors(out, flag="--out"):  # read-only, full, a file in the way: one line
        out.mkdir(parents=True, exist_ok=True)
    png = out / f"episode-{episode:06d}.png"
    written = [png]
    try:
        with output_errors(out, flag="--out"):
            if not cv2.imwrite(str(png), grid[..., ::-1]):  # cv2 says False instead of raising
                with open(png, "wb"):  # the OSError that says why
                    pass
                raise OSError(errno.EIO, "cannot write the PNG", str(png))
        if mp4:
            for key, frames in videos.items():
                path = out / f"episode-{episode:06d}-{key.replace('/', '_')}.mp4"
                written.append(path)
                write_mp4(path, frames, reader.fps)
    except BaseException:
        with contextlib.suppress(OSError):  # where nothing could be written, nothing to remove
            for path in written:
                path.unlink(missing_ok=True)
            if created and not any(out.iterdir()):
                out.rmdir()
        raise
    return written


def write_mp4(path: Path, frames: list[np.ndarray], fps: int) -> None:
    """RGB uint8 frames -> an MPEG-4 file (even sizes, as yuv420p needs)."""
    import av

    with av.open(str(path), "w") as container:
        stream = container.add_stream("mpeg4", rate=fps)
        stream.height, stream.width = frames[0].shape[0] // 2 * 2, frames[0].shape[1] // 2 * 2
        stream.pix_fmt = "yuv420p"
        for frame in frames:
            vf = av.VideoFrame.from_ndarray(
                np.ascontiguousarray(frame[: stream.height, : stream.width]), format="rgb24"
            )
            for packet in stream.encode(vf):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
