"""Temporal windows: weights, renormalisation at episode borders, invalid frames."""

from __future__ import annotations

import numpy as np
import pytest

from gaze_prep.aggregate import WindowWeights, aggregate, window_kernel


def one_hot_frames(n: int) -> np.ndarray:
    """Frame t puts all its mass on pixel t of a 1 x n map, so aggregates show which frames mixed."""
    h = np.zeros((n, 1, n), np.float32)
    h[np.arange(n), 0, np.arange(n)] = 2.0  # not normalised on purpose
    return h


def test_uniform_window_renormalises_at_borders():
    agg, ok = aggregate(one_hot_frames(6), np.ones(6, bool), window=2, weights=WindowWeights.uniform)
    assert ok.all()
    assert np.allclose(agg[0, 0], [1 / 3, 1 / 3, 1 / 3, 0, 0, 0])  # frames 0..2 only
    assert np.allclose(agg[3, 0], [0, 0.2, 0.2, 0.2, 0.2, 0.2])  # full window 1..5
    assert np.allclose(agg[5, 0], [0, 0, 0, 1 / 3, 1 / 3, 1 / 3])
    assert np.allclose(agg.sum(axis=(1, 2)), 1)


def test_gaussian_weights():
    offsets, w = window_kernel(2, WindowWeights.gaussian, sigma=1.0)
    assert offsets.tolist() == [-2, -1, 0, 1, 2]
    assert np.allclose(w, np.exp(-(offsets**2) / 2))
    agg, _ = aggregate(
        one_hot_frames(5), np.ones(5, bool), window=2, weights=WindowWeights.gaussian, sigma=1.0
    )
    assert np.allclose(agg[2, 0], w / w.sum())


def test_causal_window_never_looks_ahead():
    agg, _ = aggregate(one_hot_frames(6), np.ones(6, bool), window=3, weights=WindowWeights.causal)
    for t in range(6):
        assert np.allclose(agg[t, 0, t + 1 :], 0), f"frame {t} saw the future"
    assert np.allclose(agg[4, 0], [0, 0.25, 0.25, 0.25, 0.25, 0])


def test_invalid_frames_leave_the_window():
    valid = np.array([True, False, True, False, False, False, False])
    agg, ok = aggregate(one_hot_frames(7), valid, window=1, weights=WindowWeights.uniform)
    assert np.allclose(agg[1, 0], [0.5, 0, 0.5, 0, 0, 0, 0])  # its own invalid frame drops out
    assert ok.tolist() == [True, True, True, True, False, False, False]
    assert np.allclose(agg[5], 0)  # no valid frame within reach -> zero map, not a made-up one


def test_window_zero_is_per_frame_normalisation():
    h = one_hot_frames(4)
    agg, _ = aggregate(h, np.ones(4, bool), window=0)
    assert np.allclose(agg, h / 2)


def test_bad_window():
    with pytest.raises(ValueError):
        window_kernel(-1, WindowWeights.uniform)
    with pytest.raises(ValueError):
        window_kernel(2, WindowWeights.gaussian, sigma=0)
