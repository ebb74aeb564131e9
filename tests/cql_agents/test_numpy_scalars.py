"""Numpy numbers are numbers, and files that are not models say so.

Every hyperparameter takes what the Python number type it stands for takes: numpy scalars of any
width and 0-d arrays, never a bool. Each is stored as a Python float or int, so a team made with
``np.float32(0.9)`` learns exactly as one made with ``float(np.float32(0.9))`` (an exact float64),
on either backend. `observe` takes every action its agent's ``Discrete.contains`` takes (a bool
excepted) and refuses the rest naming the agent.
"""

from __future__ import annotations

import json
from dataclasses import fields

import numpy as np
import pytest
from equality import assert_same

from cql_agents import ALGORITHMS, CQL, DistributedQ, HystereticQ, TabularTeam
from cql_agents.config import CQLConfig, DistributedQConfig, HystereticConfig, TabularConfig
from topo_nav_env import grid_v0

FLOAT_TYPES = [np.float16, np.float32, np.float64, np.longdouble, lambda v: np.array(v, np.float32)]
FLOAT_IDS = ["float16", "float32", "float64", "longdouble", "0-d float32 array"]
INT_TYPES = [np.int8, np.int16, np.int32, np.int64, np.uint8, np.uint64, np.longlong, np.array]
INT_IDS = ["int8", "int16", "int32", "int64", "uint8", "uint64", "longlong", "0-d array"]

# (parameter, a valid value, the algorithm that uses it); every float field of every config
FLOATS = [
    ("gamma", 0.9, CQL),
    ("q_init", 2.5, CQL),
    ("omega", 0.7, CQL),
    ("alpha", 0.1, HystereticQ),
    ("beta", 0.01, HystereticQ),
    ("explore_start", 0.3, CQL),
    ("explore_scale", 50.0, CQL),
    ("explore_power", 0.6, CQL),
    ("temperature_start", 2.0, CQL),
    ("temperature_scale", 20.0, CQL),
    ("temperature_power", 0.2, CQL),
    ("epsilon_c", 0.1, CQL),
    ("epsilon_p", 0.3, CQL),
]
INTS = [("k", 2, CQL), ("m", 12, CQL), ("replay", 2, CQL), ("buffer_size", 100, CQL)]
INTS += [("max_states", 100, CQL)]


def grid():
    return grid_v0.parallel_env(size=2)


def test_every_number_field_is_covered():
    """A config field added later must be a float, an int or a string (or this test, and the
    conversions of `TabularConfig._as_python`, need updating)."""
    covered = {name for name, _, _ in FLOATS + INTS} | {
        "state_key",
        "tables",
        "epsilon_scope",
        "tie_break",
    }
    for config in (TabularConfig, CQLConfig, DistributedQConfig, HystereticConfig):
        assert {f.name for f in fields(config)} <= covered
        assert {str(f.type) for f in fields(config)} <= {"float", "float | None", "int", "str"}


@pytest.mark.parametrize("make", FLOAT_TYPES, ids=FLOAT_IDS)
@pytest.mark.parametrize(("name", "value", "cls"), FLOATS, ids=[f[0] for f in FLOATS])
def test_numpy_floats_are_accepted_as_python_floats(name, value, cls, make):
    number = make(value)
    team = cls(grid(), seed=0, **{name: number})
    stored = getattr(team.config, name)
    assert type(stored) is float and stored == float(number)
    assert type(team.hyperparameters[name]) is float


@pytest.mark.parametrize("make", INT_TYPES, ids=INT_IDS)
@pytest.mark.parametrize(("name", "value", "cls"), INTS, ids=[i[0] for i in INTS])
def test_numpy_integers_are_accepted_as_python_ints(name, value, cls, make):
    team = cls(grid(), seed=0, **{name: make(value)})
    stored = getattr(team.config, name)
    assert type(stored) is int and stored == value


@pytest.mark.parametrize("make", INT_TYPES, ids=INT_IDS)
def test_numpy_integers_for_the_team_and_learn(make):
    """`k` alone (the default `m` is ``k (N + 2)``), the seed, the budget and `learn`'s counts."""
    team = CQL(grid(), k=make(2), seed=make(5), max_table_bytes=np.int64(1 << 30))
    assert team.learners[0].m == 8 and type(team.learners[0].m) is int
    assert team.seed == 5 and type(team.seed) is int
    assert CQL(grid(), seed=5).env_seed == team.env_seed
    team.learn(make(60), log_interval=make(20))
    assert team.num_timesteps == 60 and len(team.logger.records) == 3
    assert json.loads(json.dumps(team.hyperparameters)) == team.hyperparameters


def snapshot(team: TabularTeam) -> dict:
    return {
        "tables": [learner.tables() for learner in team.learners],
        "streams": [learner.stream.get_state() for learner in team.learners],
        "rows": [
            {k: v for k, v in row.items() if k not in ("wall_time", "steps_per_second")}
            for row in team.logger.records
        ],
    }


NUMPY_HYPER = {
    "gamma": np.float32(0.9),
    "q_init": np.float16(3.3),
    "alpha": np.array(0.15, np.float32),
    "beta": np.float16(0.01),
    "explore_start": np.float32(0.4),
    "temperature_start": np.longdouble(2.2),
    "replay": np.int8(2),
}


def test_numpy_hyperparameters_learn_as_their_python_values():
    """Before, ``np.float32`` gamma and ``np.float16`` beta reached the learners as they were, so
    the Python backend computed in float32/float16 (numpy 2 keeps a scalar's width against
    Python floats); the values are now the same float64s either way."""
    python_hyper = {n: int(v) if n == "replay" else float(v) for n, v in NUMPY_HYPER.items()}
    numpy_team = HystereticQ(grid(), seed=3, **NUMPY_HYPER).learn(3_000, log_interval=500)
    python_team = HystereticQ(grid(), seed=3, **python_hyper).learn(3_000, log_interval=500)
    assert_same(snapshot(numpy_team), snapshot(python_team))
    assert numpy_team.hyperparameters == python_team.hyperparameters


def test_numpy_hyperparameters_learn_alike_on_both_backends():
    pytest.importorskip("numba")
    python = HystereticQ(grid(), seed=3, **NUMPY_HYPER).learn(3_000, log_interval=500)
    numba = HystereticQ(grid(), seed=3, backend="numba", **NUMPY_HYPER)
    assert_same(snapshot(python), snapshot(numba.learn(3_000, log_interval=500)))


def test_numpy_hyperparameters_save_and_load(tmp_path):
    path = tmp_path / "model.npz"
    team = HystereticQ(grid(), seed=3, **NUMPY_HYPER).learn(500)
    team.save(path)
    loaded = HystereticQ.load(path, env=grid())
    assert loaded.hyperparameters == team.hyperparameters
    assert_same(snapshot(loaded), snapshot(team))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"gamma": True}, r"gamma must be in \(0, 1\], got True"),
        ({"gamma": np.bool_(True)}, r"gamma must be in \(0, 1\], got np\.True_"),
        ({"q_init": np.array(True)}, r"q_init must be a finite number, got array\(True\)"),
        ({"omega": np.array([0.8])}, r"omega must be a finite number, got array\(\[0\.8\]\)"),
        ({"epsilon_c": np.complex64(0.1)}, r"epsilon_c must be a finite number"),
        ({"gamma": np.float32("nan")}, r"gamma must be in \(0, 1\], got np\.float32\(nan\)"),
        ({"gamma": np.float32(1.5)}, r"gamma must be in \(0, 1\], got 1\.5"),
        ({"q_init": np.float64("inf")}, r"q_init must be a finite number, got np\.float64\(inf\)"),
        ({"q_init": 10**400}, r"q_init must be a finite number, got 10{400}$"),
        ({"explore_start": np.float16(1.5)}, r"explore_start is a probability, must be <= 1"),
        ({"epsilon_p": np.float32(0.5)}, r"epsilon_p must be in \(0, 0\.5\)"),
        ({"k": True}, r"k \(the K-sample size\) must be an integer >= 1, got True"),
        ({"k": np.float64(3.0)}, r"k \(the K-sample size\) must be an integer >= 1"),
        ({"m": np.bool_(True)}, r"m \(history length\) must be an integer >= k"),
        ({"m": np.array(12.0)}, r"m \(history length\) must be an integer >= k"),
        ({"m": np.int64(11)}, r"m \(history length\) must be an integer >= k\(N\+2\) = 12"),
        ({"m": np.array([12])}, r"m \(history length\) must be an integer >= k"),
        ({"replay": np.bool_(False)}, r"replay must be an integer >= 0, got np\.False_"),
        ({"buffer_size": np.array(0)}, r"buffer_size must be an integer >= 1, got 0"),
        ({"max_states": np.array(True)}, r"max_states must be an integer >= 1"),
        ({"max_table_bytes": np.uint8(0)}, r"max_table_bytes must be an integer >= 1"),
    ],
    ids=repr,
)
def test_bools_and_other_non_numbers_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        CQL(grid(), **kwargs)


@pytest.mark.parametrize(
    "bad", [True, np.bool_(True), np.array(0), np.array(10.0), 2.0, np.float32(5)], ids=repr
)
def test_learn_refuses_non_integer_counts(bad):
    """(``learn(True)`` used to run one step.)"""
    team = CQL(grid(), seed=0)
    with pytest.raises(ValueError, match="total_timesteps must be an integer >= 1"):
        team.learn(bad)
    with pytest.raises(ValueError, match="log_interval must be an integer >= 1"):
        team.learn(10, log_interval=bad)
    assert team.num_timesteps == 0


def test_the_schedules_store_python_floats():
    team = HystereticQ(grid(), **NUMPY_HYPER)
    for schedule in (team.step_size, team.explore, team.temperature):
        values = [getattr(schedule, f.name) for f in fields(schedule)]
        assert all(type(v) is float for v in values if not isinstance(v, str | type(None)))
    assert type(team.learners[0].gamma) is float and type(team.learners[0].beta) is float


# ---------------------------------------------------------------------- actions
ACTIONS = [
    *(make(2) for make in INT_TYPES),
    np.array(3, np.uint16),
    True,
    np.bool_(True),
    np.array(True),
    2.0,
    np.float32(1),
    "1",
    np.array([1]),
    np.array([[2]]),
    4,
    -1,
    np.int64(7),
    2**70,
    None,
]


def _contains(space, action) -> bool:
    try:
        return bool(space.contains(action))
    except OverflowError:  # gymnasium converts to int64 first
        return False


def _transition(team: TabularTeam):
    env = team.env
    observations, infos = env.reset(seed=0)
    actions = team.act(observations, infos)
    after = env.step(actions)
    return observations, actions, after


@pytest.mark.parametrize("name", ["cql", "central-q", "distributed-q"])
@pytest.mark.parametrize("action", ACTIONS, ids=repr)
def test_observe_takes_what_discrete_contains_takes(name, action):
    """Accepted exactly when the agent's space contains it (a bool excepted), then learned from
    as the Python int; refused naming the agent otherwise."""
    team, reference = ALGORITHMS[name](grid(), seed=0), ALGORITHMS[name](grid(), seed=0)
    space = team.env.action_space("robot_1")
    observations, actions, (nxt, rewards, terms, truncs, _) = _transition(team)
    _transition(reference)
    given = {**actions, "robot_1": action}
    if isinstance(action, bool | np.bool_) or not _contains(space, action):
        with pytest.raises(ValueError, match=r"action .* of robot_1 is not in its action space"):
            team.observe(observations, given, rewards, nxt, terms, truncs)
        return
    team.observe(observations, given, rewards, nxt, terms, truncs)
    reference.observe(
        observations, {**actions, "robot_1": int(action)}, rewards, nxt, terms, truncs
    )
    assert_same([lr.tables() for lr in team.learners], [lr.tables() for lr in reference.learners])


def test_observe_refuses_an_unknown_agent():
    team = CQL(grid(), seed=0)
    observations, actions, (nxt, rewards, terms, truncs, _) = _transition(team)
    with pytest.raises(ValueError, match=r"unknown agent 'robot_9' in actions"):
        team.observe(observations, {**actions, "robot_9": 0}, rewards, nxt, terms, truncs)


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
def test_predict_and_act_give_python_ints_the_spaces_contain(name):
    """Their actions go straight back into `observe` and into the env's `step`."""
    team = ALGORITHMS[name](grid(), seed=1)
    observations, actions, (nxt, rewards, terms, truncs, _) = _transition(team)
    team.observe(observations, actions, rewards, nxt, terms, truncs)
    for chosen in (actions, team.predict(nxt), team.predict(nxt, deterministic=False)):
        for agent, action in chosen.items():
            assert type(action) is int and team.env.action_space(agent).contains(action)


# ---------------------------------------------------------------------- files that are not models
def _not_models(tmp_path) -> dict[str, object]:
    files = {
        "plain.npy": lambda p: np.save(p, np.arange(6.0)),
        "objects.npy": lambda p: np.save(p, np.array([{"a": 1}], dtype=object), allow_pickle=True),
        "random.npz": lambda p: p.write_bytes(np.random.default_rng(0).bytes(4096)),
        "pickled-meta.npz": lambda p: np.savez(p, meta=np.array([{}], dtype=object)),
        "empty": lambda p: p.write_bytes(b""),
    }
    paths = {}
    for name, write in files.items():
        write(tmp_path / name)
        paths[name] = tmp_path / name
    model = tmp_path / "model.npz"
    CQL(grid(), seed=0).learn(200).save(model)
    data = model.read_bytes()
    paths["truncated model"] = tmp_path / "truncated.npz"
    paths["truncated model"].write_bytes(data[: len(data) // 2])
    return paths


@pytest.mark.parametrize("cls", [TabularTeam, *ALGORITHMS.values()], ids=lambda c: c.__name__)
def test_files_that_are_not_models_say_so(tmp_path, cls):
    """No numpy advice to pass allow_pickle, no bare KeyError: one ValueError naming the file."""
    for label, path in _not_models(tmp_path).items():
        with pytest.raises(ValueError, match="is not a saved topo-nav model") as caught:
            cls.load(path, env=grid())
        assert str(path) in str(caught.value), label
        assert "allow_pickle" not in str(caught.value), label


@pytest.mark.parametrize(
    ("cls", "member"),
    [
        (CQL, "meta"),
        (CQL, "robot0/q"),
        (CQL, "robot0/history"),  # (CQL's robots share one table: saved once, as robot0's)
        (CQL, "robot0/global_min"),
        (CQL, "robot0/replay_s2"),
        (DistributedQ, "robot1/policy"),
        (HystereticQ, "robot0/n_sa"),
    ],
)
def test_a_missing_array_is_named(tmp_path, cls, member):
    source, path = tmp_path / "full.npz", tmp_path / "missing.npz"
    cls(grid(), seed=0).learn(200).save(source)
    with np.load(source) as data:
        arrays = {name: data[name] for name in data.files if name != member}
    np.savez_compressed(path, **arrays)
    with pytest.raises(ValueError, match=rf"missing\.npz.*: it has no array {member}$"):
        cls.load(path, env=grid())
