"""The kNN index every stage queries (registration.preprocess.knn_index / nearest)."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from registration.preprocess import knn_index, nearest


@pytest.mark.parametrize("k", [1, 5])
def test_nearest_matches_brute_force_and_open3ds_index(k):
    rng = np.random.default_rng(3)
    points = rng.uniform(-50.0, 50.0, (3000, 3))  # mm
    queries = rng.uniform(-60.0, 60.0, (400, 3))
    idx, d2 = nearest(knn_index(points), queries, k)
    assert idx.shape == d2.shape == (400, k) and idx.dtype == np.int64

    brute = np.sum((queries[:, None, :] - points[None, :, :]) ** 2, axis=2)
    order = np.argsort(brute, axis=1)[:, :k]
    np.testing.assert_array_equal(idx, order)
    np.testing.assert_allclose(d2, np.take_along_axis(brute, order, axis=1), rtol=1e-12, atol=1e-9)

    # The same answer as Open3D's tensor index, which the pipeline used before.
    o3d_index = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(points))
    o3d_index.knn_index()
    o3d_idx, o3d_d2 = o3d_index.knn_search(o3d.core.Tensor(queries), k)
    np.testing.assert_array_equal(idx, o3d_idx.numpy())
    np.testing.assert_allclose(d2, o3d_d2.numpy(), rtol=1e-12, atol=1e-9)


def test_nearest_returns_at_most_the_indexed_points():
    points = np.array([[0.0, 0, 0], [1, 0, 0], [0, 2, 0], [0, 0, 3]])
    idx, d2 = nearest(knn_index(points), np.array([[0.1, 0.0, 0.0]]), 7)
    assert idx.shape == (1, 4)
    np.testing.assert_array_equal(idx[0], [0, 1, 2, 3])
    assert np.all(np.isfinite(d2)) and np.all(np.diff(d2[0]) >= 0)


def test_an_empty_index_is_a_clear_error():
    with pytest.raises(ValueError, match="no points"):
        knn_index(np.zeros((0, 3)))


def test_a_non_finite_query_is_a_clear_error():
    index = knn_index(np.random.default_rng(0).uniform(0, 1, (50, 3)))
    with pytest.raises(ValueError, match="1 of 2 points are not finite"):
        nearest(index, np.array([[0.5, 0.5, 0.5], [np.nan, 0.0, 0.0]]))
