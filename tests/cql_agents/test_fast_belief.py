"""The compiled backend on the belief wrapper: the kernel's sensor and exact filter against the
Python `BeliefStateWrapper`, step by step, and whole `learn` runs of CQL and every baseline
against the Python backend (tables, streams, logs, the base env's and the sensor's random
streams, the belief afterwards), continuing across backends, and the configurations it refuses.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("numba")

from equality import assert_same  # noqa: E402

from cql_agents import ALGORITHMS, CQL, CentralQ, IndependentQ  # noqa: E402
from topo_nav_env import grid_v0, maze_v0, topo_v0  # noqa: E402
from topo_nav_env.solve import value_iteration  # noqa: E402
from topo_nav_env.wrappers import BeliefStateWrapper  # noqa: E402

WORLDS = {
    "grid2": lambda **kw: grid_v0.parallel_env(size=2, **kw),
    "grid3": lambda **kw: grid_v0.parallel_env(size=3, **kw),
    "maze": maze_v0.parallel_env,
}
STEPS = {"grid2": 3_000, "grid3": 3_000, "maze": 3_000}
TIMING = ("wall_time", "steps_per_second")


def three_robots(**kwargs):
    """Three robots on the default ring, each going three places on."""
    return topo_v0.parallel_env(starts=[0, 3, 6], goals=[3, 6, 1], **kwargs)


def wrapped(world: str, noise: float, **kwargs) -> BeliefStateWrapper:
    return BeliefStateWrapper(WORLDS[world](), sensor_noise=noise, output="mls", **kwargs)


def sim_state(wrapper) -> dict:
    state = wrapper.get_sim_state()
    state["belief"] = wrapper.belief
    return state


def snapshot(team) -> dict:
    """Everything learning leaves behind, but the timing columns of the log."""
    wrapper, world = team.env, team.env.unwrapped
    return {
        "tables": [learner.tables() for learner in team.learners],
        "streams": [learner.stream.get_state() for learner in team.learners],
        "predict_streams": [stream.get_state() for stream in team.predict_streams],
        "explored": [learner.explored for learner in team.learners],
        "world": (
            world.np_random.bit_generator.state,
            world._uniforms[world._next_uniform :],
            world.joint_state,
            world._cycles,
            world.agents,
            world.last_collision,
        ),
        "wrapper": sim_state(wrapper),
        "observations": {a: o.tolist() for a, o in team.training.observations.items()},
        "infos": team.training.infos,
        "rows": [{k: v for k, v in r.items() if k not in TIMING} for r in team.logger.records],
        "counters": (
            team.num_timesteps,
            team.training.episodes,
            team.training.cumulative,
            team.training.episode_return,
        ),
    }


# ---------------------------------------------------------------------- the filter, step by step
def compiled_filter(wrapper):
    """The kernel's belief arrays for `wrapper` and functions stepping them like the wrapper."""
    from cql_agents.fast import arrays as kernel
    from cql_agents.fast import belief_kernel
    from cql_agents.fast.state import belief_arrays, belief_write_back

    belief = belief_arrays(wrapper, wrapper.unwrapped.model)

    def step(state, joint, terminated):
        belief_kernel.belief_step(state, joint, terminated, belief)
        assert not belief.state.ints[kernel.B_ERROR]
        belief_write_back(wrapper, belief.state)

    def reset(state):
        belief_kernel.belief_reset(state, belief)
        assert not belief.state.ints[kernel.B_ERROR]
        belief_write_back(wrapper, belief.state)

    return step, reset


@pytest.mark.parametrize(
    ("make", "noise", "factored"),
    [
        (WORLDS["grid2"], 0.35, None),
        (WORLDS["grid3"], 0.1, None),
        (WORLDS["grid3"], 0.3, False),
        (maze_v0.parallel_env, 0.3, None),
        (topo_v0.parallel_env, 0.3, None),
        (lambda **kw: three_robots(**kw), 0.3, None),
        (WORLDS["grid2"], 0.0, None),
    ],
    ids=["grid2", "grid3", "grid3-joint", "maze", "topo", "topo-3-robots", "grid2-exact"],
)
def test_kernel_filter_is_the_wrapper_step_by_step(make, noise, factored):
    """Two wrappers on two copies of a world driven by the same actions, one filtering in
    Python, the other in the kernel (its state handed over by get/set_sim_state every step):
    equal sensor streams, readings and beliefs after every step and reset, through the joint
    fallback, the terminal conditioning and (long episodes) the rescaling of small totals."""
    python = BeliefStateWrapper(make(max_cycles=400), noise, factored=factored)
    compiled = BeliefStateWrapper(make(max_cycles=400), noise, factored=factored)
    counts = {"joint": 0, "terminated": 0, "rescaled": 0, "episodes": 0}
    rng = np.random.default_rng(0)
    model = python.unwrapped.model
    greedy = value_iteration(model).argmax(axis=1)  # so that episodes reach the goals
    python.reset(seed=1)
    compiled.reset(seed=1)
    step, reset = compiled_filter(compiled)  # the kernel arrays of the reset state
    world = compiled.unwrapped
    for _ in range(2_500):
        if not python.agents:
            counts["episodes"] += 1
            python.reset()
            world.reset()
            reset(world.joint_state)
        else:
            # odd episodes: random actions (long ones: small totals); even: mostly optimal
            joint = int(greedy[world.joint_state])
            if counts["episodes"] % 2 or rng.random() < 0.2:
                joint = int(rng.integers(model.num_joint_actions))
            actions = dict(zip(python.possible_agents, model.decode_actions(joint), strict=True))
            actions = {a: int(x) for a, x in actions.items()}
            _, _, terms, _, _ = python.step(actions)
            world.step(actions)
            step(world.joint_state, joint, bool(terms["robot_0"]))
            counts["terminated"] += bool(terms["robot_0"])
        held = python.get_sim_state()
        counts["joint"] += held["joint"] is not None
        if held["joint"] is None:
            counts["rescaled"] += max(held["sums"]) == 1.0
        assert_same(sim_state(python), sim_state(compiled))
    assert counts["terminated"] >= 2
    if noise > 0 and factored is None:
        assert counts["joint"] > counts["terminated"] or make is not WORLDS["grid2"]
    if make is maze_v0.parallel_env:
        assert counts["rescaled"] > 0


# ---------------------------------------------------------------------- whole runs
CASES = [(world, noise) for world in WORLDS for noise in (0.0, 0.2)]


@pytest.mark.parametrize(("world", "noise"), CASES, ids=[f"{w}-{n}" for w, n in CASES])
@pytest.mark.parametrize("name", list(ALGORITHMS))
def test_identical_to_python(world, noise, name):
    cls, steps = ALGORITHMS[name], STEPS[world]
    python = cls(wrapped(world, noise), seed=7).learn(steps, log_interval=500)
    numba = cls(wrapped(world, noise), seed=7, backend="numba").learn(steps, log_interval=500)
    assert len(python.logger.records) == steps // 500
    assert not math.isnan(python.logger.records[-1]["optimal_action_rate"])
    assert_same(snapshot(python), snapshot(numba))


@pytest.mark.parametrize("cls", [CQL, CentralQ, IndependentQ])
def test_backends_continue_each_other(cls):
    """numba then python == python then numba == python alone, the wrapper included, and a
    callback between chunks sees the same rows."""
    make = lambda: wrapped("grid3", 0.2)  # noqa: E731
    reference = cls(make(), seed=3).learn(6_000, log_interval=500)
    first = cls(make(), seed=3, backend="numba").learn(2_500, log_interval=500)
    first.backend = "python"
    first.learn(3_500, log_interval=500)
    second = cls(make(), seed=3).learn(3_000, log_interval=500)
    second.backend = "numba"
    rows = []
    second.learn(3_000, log_interval=500, callback=rows.append)
    for other in (first, second):
        assert_same(snapshot(reference), snapshot(other))
    assert [r["step"] for r in rows] == list(range(3_500, 6_001, 500))


def test_joint_filter_wrapper_and_topo_worlds():
    for make in (
        lambda: wrapped("grid3", 0.3, factored=False),
        lambda: BeliefStateWrapper(topo_v0.parallel_env(), sensor_noise=0.3),
        lambda: BeliefStateWrapper(three_robots(), sensor_noise=0.2),
    ):
        for cls in (CQL, CentralQ):
            python = cls(make(), seed=2).learn(3_000, log_interval=500)
            numba = cls(make(), seed=2, backend="numba").learn(3_000, log_interval=500)
            assert_same(snapshot(python), snapshot(numba))


def test_wrapper_continues_where_the_kernel_stopped():
    """After `learn`, stepping the wrapper in Python continues its sensor and filter exactly."""
    teams = [CQL(wrapped("maze", 0.1), seed=5, backend=b).learn(2_000) for b in ("python", "numba")]
    rng = np.random.default_rng(0)
    for _ in range(300):
        actions = {a: int(rng.integers(3)) for a in teams[0].env.agents}
        outputs = [team.env.step(actions) for team in teams]
        assert_same(outputs[0][4], outputs[1][4])
        assert_same(sim_state(teams[0].env), sim_state(teams[1].env))
        if not teams[0].env.agents:
            for team in teams:
                team.env.reset()


def test_unsupported_wrappers_are_refused():
    cases = [
        (BeliefStateWrapper(WORLDS["grid2"](), 0.1, output="belief"), "output='belief'"),
        (BeliefStateWrapper(WORLDS["grid2"](), 0.3, filter_noise=0.1), "filter_noise"),
    ]
    for env, match in cases:
        with pytest.raises(ValueError, match=match):
            CQL(env, seed=0, backend="numba").learn(10)
    state_keyed = CQL(wrapped("grid2", 0.1), seed=0, backend="numba", state_key="state")
    with pytest.raises(ValueError, match="keyed by 'state'"):
        state_keyed.learn(10)


def test_zero_likelihood_is_an_error():
    """A filter that believes the sensor exact meets impossible readings: the Python wrapper
    restarts its belief, the kernel stops with an error (check_env prevents this setting)."""
    env = BeliefStateWrapper(WORLDS["grid3"](), sensor_noise=0.3, filter_noise=0.0)
    env.filter_noise = env.sensor_noise  # past check_env; the filter's tables stay exact
    with pytest.raises(RuntimeError, match="zero likelihood"):
        CQL(env, seed=0, backend="numba").learn(2_000)


# ---------------------------------------------------------------------- evaluation
def evaluate_python(team, env, episodes, seed, gamma=None):
    """The loop `evaluate_compiled` repeats."""
    gamma = env.unwrapped.model.gamma if gamma is None else gamma
    out = {k: [] for k in ("discounted_return", "return", "success", "collisions", "length")}
    obs, infos = env.reset(seed=seed)
    for episode in range(episodes):
        if episode:
            obs, infos = env.reset()
        discounted, discount, total, collisions, length, terminated = 0.0, 1.0, 0.0, 0, 0, False
        while env.agents:
            obs, rewards, terms, _, infos = env.step(team.predict(obs))
            reward = next(iter(rewards.values()))
            discounted += discount * reward
            discount *= gamma
            total += reward
            collisions += any(info["collision"] for info in infos.values())
            length += 1
            terminated = all(terms.values())
        for key, value in zip(
            out,
            (discounted, total, terminated and collisions == 0, collisions, length),
            strict=True,
        ):
            out[key].append(value)
    dtypes = (float, float, bool, np.int64, np.int64)
    return {k: np.array(v, dtype=d) for (k, v), d in zip(out.items(), dtypes, strict=True)}


EVAL_CASES = [
    ("grid3", 0.2, "cql"),
    ("maze", 0.1, "cql"),
    ("maze", 0.1, "central-q"),
    ("grid2", 0.3, "distributed-q"),
    ("grid2", 0.3, "joint-action-q"),
    ("maze", None, "cql"),
]


@pytest.mark.parametrize(("world", "noise", "name"), EVAL_CASES, ids=str)
def test_evaluate_compiled_is_the_python_loop(world, noise, name):
    from cql_agents.fast import evaluate_compiled

    make = WORLDS[world] if noise is None else (lambda: wrapped(world, noise))
    steps = 5_000 if world == "maze" else 3_000
    team = ALGORITHMS[name](make(), seed=1, backend="numba").learn(steps)
    other = ALGORITHMS[name](make(), seed=1, backend="numba").learn(steps)
    envs = [make(), make()]
    python = evaluate_python(team, envs[0], 12, seed=4, gamma=0.9)
    compiled = evaluate_compiled(other, envs[1], 12, seed=4, gamma=0.9)
    assert_same(python, compiled)
    assert_same(
        [s.get_state() for s in team.predict_streams],
        [s.get_state() for s in other.predict_streams],
    )
    assert [lr.explored for lr in team.learners] == [lr.explored for lr in other.learners]
    assert_same([lr.tables() for lr in team.learners], [lr.tables() for lr in other.learners])
    # the envs end alike, and go on alike
    for env in envs:
        env.reset()
    worlds = [env.unwrapped for env in envs]
    assert worlds[0].np_random.bit_generator.state == worlds[1].np_random.bit_generator.state
    assert worlds[0].joint_state == worlds[1].joint_state
    if noise is not None:
        assert_same(sim_state(envs[0]), sim_state(envs[1]))
    assert python["length"].sum() > 12


def test_evaluate_compiled_refuses_the_training_env():
    from cql_agents.fast import evaluate_compiled

    team = CQL(wrapped("grid2", 0.1), seed=0)
    with pytest.raises(ValueError, match="another instance"):
        evaluate_compiled(team, team.env, 3, seed=0)
    with pytest.raises(ValueError, match="output='mls'"):
        evaluate_compiled(team, BeliefStateWrapper(WORLDS["grid2"](), 0.1, "belief"), 3, 0)
