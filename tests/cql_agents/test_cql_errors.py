"""Bad input to the learners gets a clear ValueError/TypeError naming the parameter and bound."""

from __future__ import annotations

import numpy as np
import pytest

from cql_agents import ALGORITHMS, CQL, HystereticQ
from topo_nav_env import grid_v0, topo_v0


@pytest.fixture
def env():
    return grid_v0.parallel_env(size=2)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"k": 3, "m": 11}, r"m \(history length\) must be an integer >= k\(N\+2\) = 12"),
        ({"k": 2, "m": 7}, r"m .* >= k\(N\+2\) = 8 for k=2, N=2"),
        ({"m": 12.5}, r"m \(history length\) must be an integer"),
        ({"k": 0}, r"k \(the K-sample size\) must be an integer >= 1, got 0"),
        ({"k": -2}, r"k \(the K-sample size\) must be an integer >= 1"),
        ({"k": 1.5}, r"k \(the K-sample size\) must be an integer >= 1"),
        ({"epsilon_p": 0.5}, r"epsilon_p must be in \(0, 0\.5\)"),
        ({"epsilon_p": 0.0}, r"epsilon_p must be > 0"),
        ({"epsilon_p": 0.7}, r"epsilon_p must be in \(0, 0\.5\)"),
        ({"epsilon_c": -0.1}, r"epsilon_c must be >= 0"),
        ({"epsilon_c": float("nan")}, r"epsilon_c must be a finite number, got nan"),
        ({"epsilon_p": float("nan")}, r"epsilon_p must be a finite number, got nan"),
        ({"epsilon_scope": "pair"}, r"epsilon_scope must be 'state' or 'global'"),
        ({"tie_break": "random"}, r"tie_break must be one of \('value', 'uniform'\), got 'random'"),
    ],
)
def test_cql_parameters(env, kwargs, match):
    with pytest.raises(ValueError, match=match):
        CQL(env, **kwargs)


def test_m_bound_counts_the_agents():
    three = topo_v0.parallel_env(starts=(0, 2, 4), goals=(4, 6, 0))  # a ring, N = 3
    assert len(three.possible_agents) == 3
    with pytest.raises(ValueError, match=r"k\(N\+2\) = 15 for k=3, N=3"):
        CQL(three, m=14)
    assert CQL(three).learners[0].m == 15  # the default is the bound itself
    CQL(grid_v0.parallel_env(size=2), m=12)


COMMON = [
    ({"gamma": 0.0}, r"gamma must be in \(0, 1\], got 0\.0"),
    ({"gamma": 1.5}, r"gamma must be in \(0, 1\]"),
    ({"gamma": -0.5}, r"gamma must be in \(0, 1\]"),
    ({"gamma": "0.9"}, r"gamma must be in \(0, 1\]"),
    ({"q_init": float("nan")}, r"q_init must be a finite number"),
    ({"q_init": float("inf")}, r"q_init must be a finite number"),
    ({"omega": 0.5}, r"omega must be in \(0\.5, 1\]"),
    ({"omega": 1.2}, r"omega must be in \(0\.5, 1\]"),
    ({"omega": -1.0}, r"omega must be > 0"),
    ({"alpha": 0.0}, r"alpha must be > 0"),
    ({"alpha": -0.1}, r"alpha must be > 0"),
    ({"alpha": 1.5}, r"alpha must be in \(0, 1\]"),
    ({"explore_start": 1.5}, r"explore_start is a probability, must be <= 1"),
    ({"explore_start": -0.1}, r"explore_start must be >= 0"),
    ({"explore_scale": 0.0}, r"explore_scale must be > 0"),
    ({"explore_power": -1.0}, r"explore_power must be >= 0"),
    ({"temperature_start": 0.0}, r"temperature_start must be > 0"),
    ({"temperature_start": -1.0}, r"temperature_start must be > 0"),
    ({"temperature_scale": -2.0}, r"temperature_scale must be > 0"),
    ({"temperature_power": -0.5}, r"temperature_power must be >= 0"),
    ({"backend": "cuda"}, r"backend must be one of \('python', 'numba'\), got 'cuda'"),
    ({"replay": -1}, r"replay must be an integer >= 0, got -1"),
    ({"replay": 1.5}, r"replay must be an integer >= 0, got 1\.5"),
    ({"replay": True}, r"replay must be an integer >= 0, got True"),
    ({"buffer_size": 0}, r"buffer_size must be an integer >= 1, got 0"),
    # NaN passes every comparison: explore_start=nan turned exploration off
    ({"gamma": float("nan")}, r"gamma must be in \(0, 1\], got nan"),
    ({"omega": float("nan")}, r"omega must be a finite number, got nan"),
    ({"alpha": float("nan")}, r"alpha must be a finite number, got nan"),
    ({"alpha": float("inf")}, r"alpha must be a finite number, got inf"),
    ({"explore_start": float("nan")}, r"explore_start must be a finite number, got nan"),
    ({"explore_scale": float("nan")}, r"explore_scale must be a finite number, got nan"),
    ({"explore_scale": float("inf")}, r"explore_scale must be a finite number, got inf"),
    ({"explore_power": float("nan")}, r"explore_power must be a finite number, got nan"),
    ({"temperature_start": float("inf")}, r"temperature_start must be a finite number"),
    ({"temperature_scale": float("nan")}, r"temperature_scale must be a finite number"),
    ({"temperature_power": float("inf")}, r"temperature_power must be a finite number"),
]


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
@pytest.mark.parametrize(("kwargs", "match"), COMMON, ids=[str(k) for k, _ in COMMON])
def test_common_parameters(env, name, kwargs, match):
    if name == "hysteretic-q" and "alpha" not in kwargs and "omega" in kwargs:
        kwargs = {**kwargs, "alpha": None}  # HystereticQ's default constant alpha hides omega
    with pytest.raises(ValueError, match=match):
        ALGORITHMS[name](env, **kwargs)


@pytest.mark.parametrize(
    ("beta", "match"),
    [(-0.1, r"in \[0, 1\]"), (1.5, r"in \[0, 1\]"), (float("nan"), "a finite number")],
)
def test_hysteretic_beta(env, beta, match):
    with pytest.raises(ValueError, match=rf"beta must be {match}, got {beta}"):
        HystereticQ(env, beta=beta)


@pytest.mark.parametrize("bad", [0, -5, 2.5, "10"])
def test_learn_arguments(env, bad):
    with pytest.raises(ValueError, match="total_timesteps must be an integer >= 1"):
        CQL(env).learn(bad)
    with pytest.raises(ValueError, match="log_interval must be an integer >= 1"):
        CQL(env).learn(10, log_interval=bad)


# ---------------------------------------------------------------------- predict
@pytest.mark.parametrize("name", sorted(ALGORITHMS))
def test_predict_unknown_agent(env, name):
    model = ALGORITHMS[name](env, seed=0)
    observations, _ = env.reset(seed=0)
    with pytest.raises(ValueError, match=r"unknown agent 'robot_7'"):
        model.predict({**observations, "robot_7": observations["robot_0"]})


@pytest.mark.parametrize(
    "bad",
    [np.array([0, 4]), np.array([-1, 0]), np.array([0, 1, 2]), np.array([0.5, 1.0]), "x"],
    ids=repr,
)
def test_predict_observation_outside_space(env, bad):
    model = CQL(env, seed=0)
    observations, _ = env.reset(seed=0)
    with pytest.raises(ValueError, match=r"observation of robot_1 is outside MultiDiscrete"):
        model.predict({**observations, "robot_1": bad})


def test_distributed_q_refuses_replay(env):
    with pytest.raises(
        ValueError, match=r"replay must be 0 for DistributedQ \(a max update\), got 2"
    ):
        ALGORITHMS["distributed-q"](env, replay=2)
