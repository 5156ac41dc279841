"""Heatmap -> token distribution: sums, exact coverage, the paper's floor mode, token geometry."""

from __future__ import annotations

import numpy as np
import pytest

from gaze_common.patches import Coverage, Geometry, entropy, project, resample, uniform_patches


def algorithm1_reference(heatmap: np.ndarray, grid: int) -> np.ndarray:
    """The paper's Algorithm 1 written as loops (floor-sized patches)."""
    h, w = heatmap.shape
    heatmap = heatmap / heatmap.sum() if heatmap.sum() > 0 else heatmap
    ph, pw = h // grid, w // grid
    out = np.zeros((grid, grid))
    for i in range(grid):
        for j in range(grid):
            out[i, j] = heatmap[i * ph : (i + 1) * ph, j * pw : (j + 1) * pw].sum()
    if out.sum() == 0:
        return np.full(grid * grid, 1 / grid**2)
    return (out / out.sum()).ravel()


@pytest.mark.parametrize("geometry", list(Geometry))
@pytest.mark.parametrize("shape", [(48, 64), (50, 70), (7, 5), (1, 1)])
def test_rows_are_distributions(geometry, shape):
    rng = np.random.default_rng(0)
    heat = rng.random((6, *shape)).astype(np.float32)
    heat[2] = 0  # all-zero frame -> uniform fallback
    g = project(heat, (480, 640), 16, geometry)
    assert g.shape == (6, 256) and g.dtype == np.float32
    assert np.allclose(g.sum(axis=1), 1, atol=1e-5) and (g >= 0).all()
    assert np.allclose(g[2], uniform_patches((480, 640), 16, geometry))


def test_exact_coverage_counts_every_pixel():
    # 50 rows over 16 patches: not a multiple. A constant map must give every token the same mass,
    # which only holds if the edge rows are split by area instead of dropped.
    g = project(np.ones((1, 50, 70)), (50, 70), 16, Geometry.stretch, Coverage.exact)
    assert np.allclose(g, 1 / 256, rtol=1e-5)
    # Mass only in the last pixel row lands in the last token row.
    heat = np.zeros((1, 50, 70))
    heat[0, 49, :] = 1
    g = project(heat, (50, 70), 16).reshape(16, 16)
    assert np.allclose(g[15].sum(), 1) and np.allclose(g[:15], 0)


def test_floor_coverage_reproduces_algorithm_1_and_drops_edges():
    rng = np.random.default_rng(1)
    heat = rng.random((4, 50, 70))
    g = project(heat, (50, 70), 16, Geometry.stretch, Coverage.floor)
    for k in range(4):
        assert np.allclose(g[k], algorithm1_reference(heat[k], 16), atol=1e-6)
    edge = np.zeros((1, 50, 70))
    edge[0, 49, :] = 1  # rows 48, 49 fall outside floor(50/16)=3-pixel patches
    assert np.allclose(project(edge, (50, 70), 16, coverage=Coverage.floor), 1 / 256)
    with pytest.raises(ValueError, match="stretch"):
        project(heat, (50, 70), 16, Geometry.pad_center, Coverage.floor)


def test_pad_geometries_put_the_frame_on_the_right_tokens():
    # A 480x640 frame in a 640x640 square, 16x16 tokens of 40 px: 80 px of padding = 2 token rows.
    flat = np.ones((1, 48, 64))
    centre = project(flat, (480, 640), 16, Geometry.pad_center).reshape(16, 16)
    assert np.allclose(centre[:2], 0) and np.allclose(centre[-2:], 0)
    assert np.allclose(centre[2:14], 1 / (12 * 16))
    topleft = project(flat, (480, 640), 16, Geometry.pad_topleft).reshape(16, 16)
    assert np.allclose(topleft[12:], 0) and np.allclose(topleft[:12], 1 / (12 * 16))


@pytest.mark.parametrize(
    ("geometry", "expected"),
    [(Geometry.stretch, (8, 2)), (Geometry.pad_center, (8, 2)), (Geometry.pad_topleft, (6, 2))],
)
def test_point_mass_lands_on_its_token(geometry, expected):
    # Heatmap pixel (24, 10) of a 48x64 map over a 480x640 frame covers frame pixels y 240..250, x 100..110.
    heat = np.zeros((1, 48, 64))
    heat[0, 24, 10] = 1
    g = project(heat, (480, 640), 16, geometry).reshape(16, 16)
    # stretch: rows of 30 px -> row 8; columns of 40 px: x 100..110 -> col 2.
    # pad-center: 40 px tokens of a 640 square, y shifted by 80 -> 320..330 -> row 8; pad-topleft: row 6.
    assert g[expected] == pytest.approx(1.0)


def test_heatmap_resolution_does_not_matter_for_constant_maps():
    a = project(np.ones((1, 3, 4)), (480, 640), 16, Geometry.pad_center)
    b = project(np.ones((1, 480, 640)), (480, 640), 16, Geometry.pad_center)
    assert np.allclose(a, b, atol=1e-6)


def test_resample_and_entropy():
    heat = np.zeros((2, 48, 64))
    heat[0] = 1
    heat[1, 10, 10] = 1
    small = resample(heat, 8)
    assert small.shape == (2, 8, 8) and np.allclose(small.sum(axis=(1, 2)), 1)
    assert np.allclose(small[0], 1 / 64)
    ent = entropy(project(heat, (48, 64), 4))
    assert ent[0] == pytest.approx(np.log(16)) and ent[1] == pytest.approx(0.0, abs=1e-6)
