"""Gaze sources: baselines, spectral-residual saliency, imported fixations, the source contract."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from gaze_common.lerobot_io import LeRobotReader
from gaze_prep.errors import GazeValueError, SourceConfigError
from gaze_prep.sources import SOURCES, build_source
from gaze_prep.sources.base import CameraGaze, EpisodeContext, check_gaze
from tests.support.datasets import TINY_CAMERAS, square_center

FRONT = "observation.images.front"


def predict(reader, source, episode: int, camera: str) -> CameraGaze:
    source.prepare(reader, [camera])
    gaze = source.predict(EpisodeContext(reader, reader.episode(episode)), reader.camera(camera))
    check_gaze(gaze, reader.episode(episode).length, "test")
    return gaze


def peak_xy(heatmap: np.ndarray, frame_hw: tuple[int, int]) -> tuple[float, float]:
    """Peak of a heatmap in frame pixels."""
    r, c = np.unravel_index(np.argmax(heatmap), heatmap.shape)
    return (c + 0.5) * frame_hw[1] / heatmap.shape[1], (r + 0.5) * frame_hw[0] / heatmap.shape[0]


def test_registry_lists_issue_2_sources():
    assert {"uniform", "center", "saliency", "fixations"} <= set(SOURCES)
    with pytest.raises(SourceConfigError, match="unknown gaze source 'deepgaze'"):
        build_source("deepgaze")


def test_uniform_and_center(tiny_dataset):
    reader = LeRobotReader.open(tiny_dataset)
    u = predict(reader, build_source("uniform"), 1, FRONT)
    assert u.heatmaps.shape[0] == 7 and u.valid.all() and np.ptp(u.heatmaps) == 0
    c = predict(reader, build_source("center", {"sigma": "0.1"}), 1, FRONT)
    assert c.heatmaps.shape == (7, 48, 64)  # aspect of the 48x64 frame, 64 on the long side
    x, y = peak_xy(c.heatmaps[0], (48, 64))
    assert abs(x - 32) <= 1 and abs(y - 24) <= 1
    wide = predict(reader, build_source("center", {"sigma": "0.5"}), 1, FRONT)
    norm = [g.heatmaps[0] / g.heatmaps[0].sum() for g in (wide, c)]
    assert norm[0].max() < norm[1].max()  # a wider sigma spreads the mass


def test_saliency_finds_the_odd_square(tiny_dataset):
    reader = LeRobotReader.open(tiny_dataset)
    ep = reader.episode(2)
    gaze = predict(reader, build_source("saliency", {"resolution": "64"}), 2, FRONT)
    assert gaze.heatmaps.shape == (ep.length, 48, 64) and gaze.valid.all()
    hits = 0
    for t in range(ep.length):
        x, y = peak_xy(gaze.heatmaps[t], TINY_CAMERAS[FRONT])
        sx, sy = square_center(ep.from_index + t, TINY_CAMERAS[FRONT])
        hits += np.hypot(x - sx, y - sy) <= 8
    assert hits >= 0.8 * ep.length, f"saliency peak near the square in only {hits}/{ep.length} frames"


def write_fixations(path, rows: list[dict]):
    table = pa.Table.from_pylist(rows)
    if path.suffix == ".parquet":
        pq.write_table(table, path)
    else:
        import pyarrow.csv as pacsv

        pacsv.write_csv(table, path)
    return path


def test_fixations_in_pixels_and_normalised_units(tiny_dataset, tmp_path):
    reader = LeRobotReader.open(tiny_dataset)
    csv = write_fixations(
        tmp_path / "fix.csv",
        [
            {"episode_index": 0, "frame_index": 3, "camera": FRONT, "x": 50.0, "y": 10.0},
            {"episode_index": 0, "frame_index": 5, "camera": FRONT, "x": 8.0, "y": 40.0},
        ],
    )
    gaze = predict(reader, build_source("fixations", {"file": str(csv)}), 0, FRONT)
    assert gaze.valid.tolist() == [t in (3, 5) for t in range(12)]
    x, y = peak_xy(gaze.heatmaps[3], (48, 64))
    assert abs(x - 50) <= 1 and abs(y - 10) <= 1
    assert np.ptp(gaze.heatmaps[0]) == 0  # no fixation -> uniform map
    # Normalised coordinates and timestamps instead of frame indices, from Parquet.
    pq_file = write_fixations(
        tmp_path / "fix.parquet",
        [
            {"episode_index": 1, "timestamp": 0.4, "camera": FRONT, "x": 0.25, "y": 0.75},
        ],
    )
    src = build_source("fixations", {"file": str(pq_file)})
    gaze = predict(reader, src, 1, FRONT)
    assert src.normalized_input and gaze.valid.tolist() == [t == 4 for t in range(7)]
    x, y = peak_xy(gaze.heatmaps[4], (48, 64))
    assert abs(x - 16) <= 1 and abs(y - 36) <= 1


def test_fixations_follow_glc_label_shape(tiny_dataset, tmp_path):
    reader = LeRobotReader.open(tiny_dataset)
    csv = write_fixations(
        tmp_path / "fix.csv", [{"episode_index": 0, "frame_index": 0, "camera": FRONT, "x": 0.5, "y": 0.5}]
    )
    heat = predict(reader, build_source("fixations", {"file": str(csv)}), 0, FRONT).heatmaps[0]
    assert heat.shape == (64, 85)  # 64 label pixels on the 48-pixel side, the 64-pixel side in proportion
    row = heat[32] / heat[32].max()
    # kernel 19 -> cut off beyond 9.5 px; sigma 3.2 -> exp(-1/(2*3.2^2)) one pixel from the centre
    assert np.count_nonzero(row) == 19
    assert row[43] == pytest.approx(np.exp(-1 / (2 * 3.2**2)), rel=1e-3)


def glc_label_std_in_frame_pixels(short_side: int) -> float:
    """GLC's label written out: cv2-style 19-tap Gaussian (sigma 3.2) on the 64x64 map of the
    short-side square crop; its standard deviation in frame pixels along one axis."""
    taps = np.arange(-9, 10)
    g = np.exp(-(taps**2) / (2 * 3.2**2))
    g /= g.sum()
    std_label_px = np.sqrt((g * taps**2).sum())
    return std_label_px * short_side / 64


def test_fixation_labels_have_glc_width_on_both_axes(tiny_dataset, tmp_path):
    # The front camera is 48x64 (4:3): scaling the label to the long side made it 1.33x too wide.
    reader = LeRobotReader.open(tiny_dataset)
    csv = write_fixations(
        tmp_path / "fix.csv", [{"episode_index": 0, "frame_index": 0, "camera": FRONT, "x": 32.0, "y": 24.0}]
    )
    heat = predict(reader, build_source("fixations", {"file": str(csv)}), 0, FRONT).heatmaps[0]
    heat = heat / heat.sum()
    h, w = heat.shape
    ys = (np.arange(h) + 0.5) * 48 / h  # pixel centres in frame pixels
    xs = (np.arange(w) + 0.5) * 64 / w
    py, px = heat.sum(1), heat.sum(0)
    std_y = np.sqrt((py * (ys - (py * ys).sum()) ** 2).sum())
    std_x = np.sqrt((px * (xs - (px * xs).sum()) ** 2).sum())
    expected = glc_label_std_in_frame_pixels(48)
    assert std_y == pytest.approx(expected, rel=0.01)
    assert std_x == pytest.approx(expected, rel=0.01)


def test_fixation_table_errors(tiny_dataset, tmp_path):
    reader = LeRobotReader.open(tiny_dataset)
    bad = write_fixations(tmp_path / "bad.csv", [{"episode_index": 0, "camera": FRONT, "x": 1.0, "y": 2.0}])
    with pytest.raises(SourceConfigError, match="missing column.*frame_index"):
        build_source("fixations", {"file": str(bad)}).prepare(reader, [FRONT])
    other = write_fixations(
        tmp_path / "cam.csv", [{"episode_index": 0, "frame_index": 0, "camera": "top", "x": 1.0, "y": 2.0}]
    )
    with pytest.raises(SourceConfigError, match="camera.*top.*not in the dataset"):
        build_source("fixations", {"file": str(other)}).prepare(reader, [FRONT])
    with pytest.raises(SourceConfigError, match="needs the fixation table"):
        build_source("fixations")
    with pytest.raises(SourceConfigError, match="not found"):
        build_source("fixations", {"file": str(tmp_path / "none.csv")}).prepare(reader, [FRONT])


def test_options_are_typed_and_checked():
    assert build_source("center", {"sigma": "0.3"}).config.sigma == 0.3
    with pytest.raises(SourceConfigError, match="no option 'radius'.*sigma, resolution"):
        build_source("center", {"radius": "2"})
    with pytest.raises(SourceConfigError, match="'wide' is not a valid float"):
        build_source("center", {"sigma": "wide"})


@pytest.mark.parametrize(("bad", "message"), [(np.nan, "NaN"), (-1.0, "negative")])
def test_contract_refuses_non_distributions(bad, message):
    heat = np.ones((3, 4, 4), np.float32)
    heat[1, 2, 2] = bad
    with pytest.raises(GazeValueError, match=f"frame 1 .*{message}"):
        check_gaze(CameraGaze(heat, np.ones(3, bool)), 3, "episode 0")
    with pytest.raises(GazeValueError, match="expected heatmaps"):
        check_gaze(CameraGaze(heat, np.ones(3, bool)), 4, "episode 0")


GAZE_CAMERAS = {"observation.images.top": (24, 32), "observation.images.side": (32, 32)}


def recorded_gaze(index: int, c: int) -> tuple[float, float]:
    """The tiny gaze-feature dataset's recorded (x, y), normalised; NaN on every fourth frame."""
    if index % 4 == 3:
        return float("nan"), float("nan")
    return ((index * 0.13 + 0.3 * c) % 0.9 + 0.05, (index * 0.07 + 0.2 * c) % 0.9 + 0.05)


@pytest.fixture(scope="module")
def gaze_feature_dataset(tmp_path_factory):
    """A LeRobot dataset that carries eye-tracking as a feature: `observation.gaze` = (x, y) per camera."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        key: {"dtype": "image", "shape": (h, w, 3), "names": ["height", "width", "channels"]}
        for key, (h, w) in GAZE_CAMERAS.items()
    }
    features["observation.state"] = {"dtype": "float32", "shape": (2,), "names": ["a", "b"]}
    features["action"] = {"dtype": "float32", "shape": (2,), "names": ["a", "b"]}
    features["observation.gaze"] = {"dtype": "float32", "shape": (4,), "names": ["x0", "y0", "x1", "y1"]}
    root = tmp_path_factory.mktemp("gazefeat") / "gazefeat"
    ds = LeRobotDataset.create("local/gazefeat", fps=10, features=features, root=root, use_videos=False)
    index = 0
    for _ in range(2):
        for _ in range(6):
            frame = {key: np.full((h, w, 3), 40, np.uint8) for key, (h, w) in GAZE_CAMERAS.items()}
            frame["observation.state"] = np.zeros(2, np.float32)
            frame["action"] = np.zeros(2, np.float32)
            frame["observation.gaze"] = np.array(
                [v for c in range(2) for v in recorded_gaze(index, c)], np.float32
            )
            frame["task"] = "look"
            ds.add_frame(frame)
            index += 1
        ds.save_episode()
    ds.finalize()
    return root


def test_feature_source_reads_recorded_gaze(gaze_feature_dataset, tmp_path):
    from tests.support.prep import arrays, cli

    out = tmp_path / "sidecar"
    cli(
        "annotate",
        gaze_feature_dataset,
        "--source",
        "feature",
        "-o",
        "key=observation.gaze",
        "--patch-grid",
        "4",
        "--window",
        "0",
        "--output",
        out,
        "--no-progress",
    )
    a = arrays(out)
    cams = list(GAZE_CAMERAS)
    for index in range(12):
        for c, key in enumerate(cams):
            x, y = recorded_gaze(index, c)
            assert a["valid"][index, c] == np.isfinite(x), (index, key)  # missing -> invalid
            if np.isfinite(x):
                token = int(np.argmax(a["patches"][index, c]))
                assert (token // 4, token % 4) == (int(y * 4), int(x * 4)), (index, key)
    # the same GLC label as an imported fixation table with that point
    reader = LeRobotReader.open(gaze_feature_dataset)
    x, y = recorded_gaze(1, 0)
    table = write_fixations(
        tmp_path / "fix.csv", [{"episode_index": 0, "frame_index": 1, "camera": cams[0], "x": x, "y": y}]
    )
    fix = predict(reader, build_source("fixations", {"file": str(table), "units": "normalized"}), 0, cams[0])
    feat = predict(reader, build_source("feature", {"key": "observation.gaze"}), 0, cams[0])
    assert feat.heatmaps.shape == fix.heatmaps.shape == (6, 64, 85)
    assert np.allclose(feat.heatmaps[1], fix.heatmaps[1], atol=1e-6)
    with pytest.raises(SourceConfigError, match="no feature 'observation.eye'"):
        build_source("feature", {"key": "observation.eye"}).prepare(reader, cams)
    with pytest.raises(SourceConfigError, match="needs 2"):
        build_source("feature", {"key": "observation.gaze", "cameras": cams[0]}).prepare(reader, cams)
