"""Grid cells, projection and keys (SPEC sections 2-4)."""

from __future__ import annotations

import numpy as np
import pytest

from necsa.core import GridAbstraction, mix64, pattern_keys, projected_bounds, truncated_gaussian_projection


def test_cell_indices_clip_outside_values_to_edge_cells():
    g = GridAbstraction(np.array([0.0, -1.0]), np.array([1.0, 1.0]), grid=4)
    x = np.array([[-5.0, 0.0], [0.0, -1.0], [0.25, 0.99], [1.0, 1.0], [7.0, 3.0]])
    np.testing.assert_array_equal(g.cell_indices(x), [[0, 2], [0, 0], [1, 3], [3, 3], [3, 3]])


def test_exact_mixed_radix_keys():
    g = GridAbstraction(np.zeros(3), np.ones(3), grid=5)
    assert g.exact
    x = np.array([[0.1, 0.3, 0.5]])  # cells 0, 1, 2
    assert g.cell_keys(x).tolist() == [0 * 1 + 1 * 5 + 2 * 25]


def test_exactness_threshold():
    # 5^27 < 2^63 < 5^28
    assert GridAbstraction(np.zeros(27), np.ones(27), grid=5).exact
    assert not GridAbstraction(np.zeros(28), np.ones(28), grid=5).exact
    # 6^24 < 2^63: the paper's Atari and Ant/Humanoid setting (projection to 24, grid 6) is exact
    assert GridAbstraction(np.zeros(24), np.ones(24), grid=6).exact


def test_hashed_keys_distinguish_cells():
    rng = np.random.default_rng(0)
    g = GridAbstraction(-np.ones(40), np.ones(40), grid=8)
    assert not g.exact
    x = rng.uniform(-1, 1, size=(5000, 40))
    idx = g.cell_indices(x)
    n_cells = len({tuple(row) for row in idx.tolist()})
    assert len(np.unique(g.cell_keys(x))) == n_cells


def test_projection_is_truncated_gaussian_and_seeded():
    p = truncated_gaussian_projection(50, 24, seed=3)
    assert p.shape == (50, 24)
    assert np.abs(p).max() <= 1.0
    assert (p < 0).any() and (p > 0).any()
    np.testing.assert_array_equal(p, truncated_gaussian_projection(50, 24, seed=3))
    assert not np.array_equal(p, truncated_gaussian_projection(50, 24, seed=4))
    # a standard normal truncated to [-1, 1] has standard deviation about 0.54
    assert 0.5 < p.std() < 0.58


def test_projected_bounds_by_interval_arithmetic_hold_for_signed_matrices():
    rng = np.random.default_rng(1)
    low, high = rng.uniform(-3, 0, 8), rng.uniform(0.1, 3, 8)
    p = truncated_gaussian_projection(8, 5, seed=0)
    zl, zh = projected_bounds(low, high, p)
    assert (zl < zh).all()
    x = rng.uniform(low, high, size=(20000, 8))
    z = x @ p
    assert (z >= zl - 1e-12).all() and (z <= zh + 1e-12).all()
    # the corners reach the bounds: they are tight
    corner_low = np.where(p[:, 0] > 0, low, high)
    assert corner_low @ p[:, 0] == pytest.approx(zl[0])


def test_zero_width_counts_as_one():
    # a projection column of zeros has zero projected width
    p = np.array([[1.0, 0.0], [1.0, 0.0]])
    g = GridAbstraction(np.zeros(2), np.ones(2), grid=4, projection_dim=2, projection=p)
    assert g.cell_width.tolist() == [0.5, 1.0]
    np.testing.assert_array_equal(g.cell_indices(np.array([[0.3, 0.3]]))[0], [1, 0])


def test_pattern_keys_windows_and_short_episodes():
    cells = np.array([1, 2, 3, 1, 2, 3], dtype=np.uint64)
    k = pattern_keys(cells, 3)
    assert k.shape == (4,)
    assert k[0] == k[3]  # the same window of cells gives the same key
    assert len(set(k[:3].tolist())) == 3
    assert pattern_keys(cells[:2], 3).shape == (0,)
    assert pattern_keys(cells[:3], 3).shape == (1,)


def test_mix64_is_a_bijection_on_a_sample():
    z = np.arange(100000, dtype=np.uint64)
    assert len(np.unique(mix64(z))) == z.shape[0]
