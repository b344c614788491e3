"""TorchRL: the envs pass check_env_specs through GymWrapper and PettingZooWrapper, nested keys intact."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import tiny_predictor

from mpp_env.data.enums import ObjectType
from mpp_env.data.random_scenario import random_scenario

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # see tests/conftest.py


@pytest.fixture(scope="module")
def scenes():
    out = []
    for i in range(2):
        sc = random_scenario(i, num_tracks=10, num_steps=30, num_map_points=400, num_polylines=20)
        out.append(sc.replace(object_type=np.full(sc.num_tracks, int(ObjectType.VEHICLE))))
    return out


@pytest.fixture(scope="module")
def model():
    return tiny_predictor(horizon=10)


def test_gym_wrapper_specs(scenes, model):
    from torchrl.envs import GymWrapper
    from torchrl.envs.utils import check_env_specs

    from mpp_env.envs.replay import MPPReplay

    env = GymWrapper(MPPReplay(data=scenes, predictor=model, forecast_horizon=10))
    check_env_specs(env, seed=0)
    td = env.rollout(5)
    assert ("next", "prediction", "means") in td.keys(include_nested=True)
    assert td["next", "prediction", "means"].shape[-4:] == (8, model.cfg.num_modes, 10, 2)


def test_gym_wrapper_vector_specs(scenes):
    from torchrl.envs import GymWrapper
    from torchrl.envs.utils import check_env_specs

    import mpp_env

    env = GymWrapper(mpp_env.make_vec(3, data=scenes, predictor=None))
    check_env_specs(env, seed=0)
    assert env.batch_size == (3,)


def test_pettingzoo_wrapper_specs(scenes):
    from torchrl.envs import PettingZooWrapper
    from torchrl.envs.utils import check_env_specs

    import mpp_env

    env = PettingZooWrapper(mpp_env.parallel_env(data=scenes, predictor=None, max_controlled=3), use_mask=True)
    check_env_specs(env, seed=0)
    td = env.rollout(4)
    assert ("next", "vehicle", "observation", "road") in td.keys(include_nested=True)
