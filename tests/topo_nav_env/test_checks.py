"""One rule for numbers across the packages (`topo_nav_env.checks`): what a learner takes, a
world takes, with the same error naming the parameter."""

from __future__ import annotations

import numpy as np
import pytest

from topo_nav_env import grid_v0, warehouse_v0
from topo_nav_env.checks import check_int, check_real

NUMBERS = [0.9, np.float32(0.9), np.float64(0.9), np.array(0.9)]


@pytest.mark.parametrize("gamma", NUMBERS, ids=repr)
def test_a_world_takes_every_real_a_learner_takes(gamma):
    env = grid_v0.parallel_env(gamma=gamma)
    assert type(env.gamma) is float and env.gamma == pytest.approx(0.9)


@pytest.mark.parametrize("size", [3, np.int8(3), np.uint64(3), np.array(3)], ids=repr)
def test_a_world_takes_every_integer_a_learner_takes(size):
    assert grid_v0.parallel_env(size=size).joint_counts().num_states == 81


@pytest.mark.parametrize("bad", [True, np.bool_(True), 3.0, "3", np.array([3]), None], ids=repr)
def test_integers_refuse_bools_floats_strings_and_arrays(bad):
    with pytest.raises(ValueError, match=r"aisles must be an integer >= 1, got"):
        warehouse_v0.parallel_env(aisles=bad)
    with pytest.raises(ValueError, match=r"k must be an integer >= 2, got"):
        check_int("k", bad, 2)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), True, "0.9", None, 10**400])
def test_reals_refuse_non_finite_values_bools_and_strings(bad):
    with pytest.raises(ValueError, match=r"gamma must be a finite number, got"):
        check_real("gamma", bad)
