"""One rule for every observation value (NaN -> 0, clipped to +-OBS_LIMIT, masked rows zero, float32), in its
three implementations: numpy (observation.py), numba inside the kernels, torch (the TorchRL prediction transform)."""

import numpy as np
import torch

from mpp_env.envs import kernels, observation
from train import prediction_transform

VALUES = np.array([np.nan, np.inf, -np.inf, 2.5e4, -2.5e4, 1.0e4, 3.25, -0.0, 0.0, 1e-30])


def test_one_bound_everywhere():
    assert observation.OBS_LIMIT == kernels.OBS_LIMIT == prediction_transform.OBS_LIMIT == 1.0e4


def test_numpy_numba_and_torch_agree_on_adversarial_values():
    want = observation.finite_observation(VALUES)
    assert want.dtype == np.float32 and np.isfinite(want).all()
    np.testing.assert_array_equal(want, [0, 1e4, -1e4, 1e4, -1e4, 1e4, 3.25, 0, 0, np.float32(1e-30)])
    numba = np.array([kernels._finite32(float(v)) for v in VALUES], np.float32)
    np.testing.assert_array_equal(numba, want)
    rows = torch.from_numpy(VALUES).reshape(2, 5)
    got = prediction_transform.finite_observation(rows, torch.tensor([True, True]))
    np.testing.assert_array_equal(got.numpy().ravel(), want)


def test_masked_rows_are_zero_in_numpy_and_torch():
    x = np.full((2, 3, 2), 7.0)
    mask = np.array([[True, False, True], [False, False, True]])
    want = observation.finite_observation(x, mask)
    assert (want[~mask] == 0).all() and (want[mask] == 7).all()
    got = prediction_transform.finite_observation(torch.from_numpy(x), torch.from_numpy(mask))
    np.testing.assert_array_equal(got.numpy(), want)
