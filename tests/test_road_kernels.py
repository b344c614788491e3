"""road_kernels' hand-written selection equals numpy's partition + sort (what grid_closest used before)."""

import numpy as np
import pytest

from mpp_env.predictor.road_kernels import _smallest_sorted


@pytest.mark.parametrize("n,k,high", [(200, 64, 2**63), (64, 64, 2**63), (65, 64, 5), (500, 1, 3), (7, 3, 2),
                                      (1000, 64, 2**40)])
def test_smallest_sorted_equals_numpy_partition_and_sort(n, k, high):
    """Random keys, many repeated (small `high`), k = len, k = 1: the same k values in the same order."""
    rng = np.random.default_rng(n * 7 + k)
    for _ in range(20):
        keys = rng.integers(0, high, n, dtype=np.uint64)
        want = np.sort(np.partition(keys, k - 1)[:k]) if n > k else np.sort(keys)
        np.testing.assert_array_equal(_smallest_sorted(keys.copy(), k), want)


def test_smallest_sorted_keeps_padding_keys_last():
    """(inf, -1) padding keys (all equal, the largest) stay after every real key."""
    pad = (np.float32(np.inf).view(np.uint32).astype(np.uint64) << np.uint64(32)) | np.uint64(0xFFFFFFFF)
    keys = np.array([pad, 5, pad, 3, pad, 9, pad, pad], np.uint64)
    np.testing.assert_array_equal(_smallest_sorted(keys, 6), np.array([3, 5, 9, pad, pad, pad], np.uint64))
