"""BeliefStateWrapper: exactness against a brute-force joint Bayes filter, the sensor model,
seeding, the PettingZoo API and argument checks."""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np
import pytest
from pettingzoo import ParallelEnv
from pettingzoo.test import parallel_api_test

from topo_nav_env import grid_v0, maze_v0, topo_v0
from topo_nav_env.wrappers import BeliefStateWrapper
from topo_nav_env.wrappers.filters import JointFilter


# ---------------------------------------------------------------------- brute-force reference
def dense_transitions(model) -> np.ndarray:
    """``T[a, s, s']`` from the model's padded sparse arrays."""
    S, A = model.num_states, model.num_joint_actions
    out = np.zeros((A, S, S))
    rows = np.broadcast_to(np.arange(S)[:, None], model.next_states[:, 0].shape)
    for a in range(A):
        np.add.at(out[a], (rows, model.next_states[:, a]), model.next_probs[:, a])
    return out


def robot_likelihood(world, noise: float) -> np.ndarray:
    """``O[q, z]`` written from the sensor model's wording: the true node w.p. 1 - noise, else
    uniform over the free neighbours (the true node if none), heading read exactly."""
    motion, world_map = world.motion, world.map
    ppn = motion.poses_per_node
    num = motion.num_poses
    out = np.zeros((num, num))
    for q in range(num):
        for z in range(num):
            if q % ppn != z % ppn:
                continue
            n, m = int(motion.pose_node[q]), int(motion.pose_node[z])
            near = world_map.neighbours(n)
            if not near:
                out[q, z] = float(m == n)
            else:
                out[q, z] = (1 - noise) * (m == n) + noise * (m in near) / len(near)
    return out


class BruteFilter:
    """Dense joint Bayes filter conditioned on readings and the termination flag."""

    def __init__(self, env, noise: float) -> None:
        base = env.unwrapped
        self.model = base.model
        self.T = dense_transitions(self.model)
        self.O = robot_likelihood(base.world, noise)
        self.terminal = np.asarray(self.model.terminal, dtype=bool)

    def likelihood(self, reading) -> np.ndarray:
        out = self.O[:, reading[0]]
        for z in reading[1:]:
            out = np.multiply.outer(out, self.O[:, z])
        return out.ravel()

    def _finish(self, b, reading, terminated) -> bool:
        """Normalise ``b``; on zero mass restart from the reading alone. True if restarted."""
        mask = np.ones_like(b) if terminated is None else (self.terminal == terminated)
        b = b * mask
        restarted = not b.sum() > 0
        if restarted:
            b = self.likelihood(reading) * mask
            if not b.sum() > 0:
                b = mask.astype(float)
        self.b = b / b.sum()
        return restarted

    def reset(self, reading, start=None) -> None:
        prior = np.asarray(self.model.initial, dtype=float)
        if start is not None:
            prior = np.zeros_like(prior)
            prior[start] = 1.0
        self._finish(prior * self.likelihood(reading), reading, None)

    def step(self, joint_action: int, reading, terminated: bool) -> bool:
        b = self.T[joint_action].T @ self.b
        return self._finish(b * self.likelihood(reading), reading, terminated)


def random_actions(env, rng) -> dict[str, int]:
    return {a: int(rng.integers(env.action_space(a).n)) for a in env.agents}


def run_against_brute(env, steps, seed, noise, filter_noise=None, **kwargs) -> dict:
    """Step the wrapper and the brute-force filter side by side; return statistics."""
    fn = noise if filter_noise is None else filter_noise
    wrapped = BeliefStateWrapper(env, sensor_noise=noise, filter_noise=filter_noise, **kwargs)
    brute = BruteFilter(env, fn)
    model = brute.model
    rng = np.random.default_rng(seed)
    worst, episodes, joint_steps = 0.0, 0, 0
    obs, infos = wrapped.reset(seed=seed)
    brute.reset(infos["robot_0"]["sensor"])
    for _ in range(steps):
        belief = wrapped.belief
        worst = max(worst, float(np.abs(belief - brute.b).max()))
        assert np.isfinite(belief).all()
        assert math.isclose(belief.sum(), 1.0, rel_tol=1e-12)
        assert wrapped.most_likely_state == int(np.argmax(belief))
        joint_steps += isinstance(wrapped.belief_filter, JointFilter)
        if not wrapped.agents:
            episodes += 1
            obs, infos = wrapped.reset()
            brute.reset(infos["robot_0"]["sensor"])
            continue
        actions = random_actions(wrapped, rng)
        obs, rewards, terms, truncs, infos = wrapped.step(actions)
        joint_action = int(model.encode_actions(np.array([actions[a] for a in actions])))
        brute.step(joint_action, infos["robot_0"]["sensor"], terms["robot_0"])
    return {"worst": worst, "episodes": episodes, "joint_steps": joint_steps}


# ---------------------------------------------------------------------- exactness
@pytest.mark.parametrize("size", [2, 3])
@pytest.mark.parametrize("noise", [0.1, 0.35])
@pytest.mark.parametrize("factored", [None, False])
def test_exact_against_brute_force_grid(size, noise, factored):
    env = grid_v0.parallel_env(size=size, max_cycles=40)
    stats = run_against_brute(env, 600, seed=size, noise=noise, factored=factored)
    assert stats["worst"] < 1e-9
    assert stats["episodes"] >= 3
    if size == 2 and factored is None:
        # the readings put both robots at their goals before the end: the joint fallback ran
        assert stats["joint_steps"] > 0


@pytest.mark.parametrize("factored", [None, False])
def test_exact_against_brute_force_topo_ring(factored):
    env = topo_v0.parallel_env(max_cycles=30)
    stats = run_against_brute(env, 300, seed=4, noise=0.3, factored=factored)
    assert stats["worst"] < 1e-9 and stats["episodes"] >= 2


def test_zero_noise_belief_is_the_true_state():
    wrapped = BeliefStateWrapper(maze_v0.parallel_env(), sensor_noise=0.0, output="belief")
    rng = np.random.default_rng(0)
    obs, infos = wrapped.reset(seed=0)
    for _ in range(50):
        truth = wrapped.unwrapped.joint_state
        assert obs["robot_0"][truth] == 1.0 and wrapped.most_likely_state == truth
        assert infos["robot_0"]["sensor"] == infos["robot_0"]["true_state"]
        obs, _, _, _, infos = wrapped.step(random_actions(wrapped, rng))


def test_auto_picks_factored_for_builtin_worlds():
    for env in (grid_v0.parallel_env(), maze_v0.parallel_env(), topo_v0.parallel_env()):
        assert BeliefStateWrapper(env).factored is True


@pytest.mark.parametrize("seed", [0, 1])
def test_factored_and_joint_agree_on_maze(seed):
    fast = BeliefStateWrapper(maze_v0.parallel_env(), sensor_noise=0.2, output="belief")
    slow = BeliefStateWrapper(maze_v0.parallel_env(), sensor_noise=0.2, factored=False)
    assert fast.factored and not slow.factored
    rng = np.random.default_rng(seed)
    obs_f, info_f = fast.reset(seed=seed)
    obs_s, info_s = slow.reset(seed=seed)
    for _ in range(25):
        assert info_f["robot_0"]["sensor"] == info_s["robot_0"]["sensor"]
        np.testing.assert_allclose(fast.belief, slow.belief, rtol=0, atol=1e-12)
        assert fast.most_likely_state == slow.most_likely_state
        np.testing.assert_array_equal(obs_f["robot_0"], fast.belief)
        actions = random_actions(fast, rng)
        obs_f, _, _, _, info_f = fast.step(actions)
        obs_s, _, _, _, info_s = slow.step(actions)


def test_generic_model_without_motions_uses_joint_path():
    env = grid_v0.parallel_env(size=3, max_cycles=30)
    env.model = dataclasses.replace(env.model, motions=None)
    wrapped = BeliefStateWrapper(env)
    assert wrapped.factored is False
    with pytest.raises(ValueError, match="factored"):
        BeliefStateWrapper(env, factored=True)
    assert run_against_brute(env, 200, seed=3, noise=0.2)["worst"] < 1e-9


def coupled_grid():
    """A 3x3 grid whose robots hesitate next to each other: when their cells are adjacent, every
    joint row is half the usual row and half "both stay" (dynamics that do not factor)."""
    env = grid_v0.parallel_env(size=3, max_cycles=30)
    model = env.model
    nodes = model.decode(np.arange(model.num_states))
    cells = np.array(env.world.map.cells)
    gap = np.abs(cells[nodes[:, 0]] - cells[nodes[:, 1]]).sum(axis=1)
    probs = model.next_probs.copy()
    for s in np.flatnonzero((gap == 1) & ~model.terminal):
        for a in range(model.num_joint_actions):
            stay = int(np.flatnonzero(model.next_states[s, a] == s)[0])
            probs[s, a] *= 0.5
            probs[s, a, stay] += 0.5
    # The wrapper (and the brute-force filter) read `env.unwrapped.model`; the env itself may keep
    # stepping from the tables it built at construction. The comparison is exact either way: both
    # filters see the same readings and share the restart rule for impossible ones.
    env.model = dataclasses.replace(model, next_probs=probs)
    return env


def test_coupled_dynamics_use_the_joint_path_exactly():
    env = coupled_grid()
    assert BeliefStateWrapper(env).factored is False
    with pytest.raises(ValueError, match="factored=True"):
        BeliefStateWrapper(env, factored=True)
    assert run_against_brute(env, 300, seed=5, noise=0.25)["worst"] < 1e-9


# ---------------------------------------------------------------------- outputs
@pytest.mark.parametrize("make", [grid_v0.parallel_env, maze_v0.parallel_env])
def test_mls_is_the_decoded_argmax(make):
    env = make()
    wrapped = BeliefStateWrapper(env, sensor_noise=0.3, output="mls", seed=1)
    model = env.unwrapped.model
    rng = np.random.default_rng(1)
    obs, _ = wrapped.reset(seed=1)
    for _ in range(60):
        best = int(np.argmax(wrapped.belief))
        assert wrapped.most_likely_state == best
        for agent in wrapped.agents:
            np.testing.assert_array_equal(obs[agent], model.decode(best))
            assert obs[agent] in wrapped.observation_space(agent)
        if not wrapped.agents:
            obs, _ = wrapped.reset()
            continue
        obs, *_ = wrapped.step(random_actions(wrapped, rng))


def test_spaces_and_belief_output():
    env = maze_v0.parallel_env()
    mls = BeliefStateWrapper(env, output="mls")
    for agent in env.possible_agents:
        assert mls.observation_space(agent) is env.observation_space(agent)
        assert mls.action_space(agent) is env.action_space(agent)
    wrapped = BeliefStateWrapper(maze_v0.parallel_env(), output="belief", seed=0)
    space = wrapped.observation_space("robot_0")
    assert space is wrapped.observation_space("robot_0") is wrapped.observation_space("robot_1")
    assert space.shape == (29584,) and space.dtype == np.float64
    obs, infos = wrapped.reset(seed=0)
    vec = obs["robot_0"]
    assert obs["robot_1"] is vec and not vec.flags.writeable
    assert vec in space and math.isclose(vec.sum(), 1.0)
    copy = wrapped.belief
    copy[:] = 0.0  # a copy: the wrapper's belief is untouched
    assert math.isclose(wrapped.belief.sum(), 1.0)
    with pytest.raises(ValueError):
        wrapped.observation_space("robot_9")


@pytest.mark.parametrize("make", [grid_v0.parallel_env, maze_v0.parallel_env, topo_v0.parallel_env])
def test_infos_keep_base_keys_and_add_sensor_and_truth_at_reset_and_step(make):
    """The base env's info keys pass through, and the wrapper adds the same keys at reset and at
    every step: reset and step infos have the same keys whenever the base env's do."""
    base, env = make(max_cycles=20), make(max_cycles=20)
    wrapped = BeliefStateWrapper(env, sensor_noise=0.2, seed=0)
    added = {"sensor", "true_state"}
    _, base_infos = base.reset(seed=0)
    _, infos = wrapped.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(60):
        assert set(infos) == set(base_infos)
        for agent in infos:
            assert set(infos[agent]) == set(base_infos[agent]) | added
            assert infos[agent]["sensor"] == infos["robot_0"]["sensor"]
            assert len(infos[agent]["sensor"]) == len(env.possible_agents)
            assert infos[agent]["true_state"] == tuple(env.unwrapped.state().tolist())
        if not wrapped.agents:
            _, base_infos = base.reset()
            _, infos = wrapped.reset()
            continue
        actions = random_actions(wrapped, rng)
        *_, base_infos = base.step(actions)
        *_, infos = wrapped.step(actions)
        assert all("collision" in info for info in infos.values())


def test_render_passes_through():
    wrapped = BeliefStateWrapper(grid_v0.parallel_env(render_mode="ansi"), seed=0)
    wrapped.reset(seed=0)
    assert wrapped.render() == wrapped.unwrapped.render()
    assert isinstance(wrapped.render(), str)


@pytest.mark.parametrize("make", [grid_v0.parallel_env, maze_v0.parallel_env])
def test_float32_belief_output(make):
    """``belief_dtype=np.float32``: the float64 belief rounded, in a float32 space; the readings,
    the filter and the most likely state are those of the float64 wrapper."""
    single = BeliefStateWrapper(make(), 0.3, "belief", seed=0, belief_dtype=np.float32)
    double = BeliefStateWrapper(make(), 0.3, "belief", seed=0)
    space = single.observation_space("robot_0")
    assert space.dtype == np.float32 and space.shape == double.observation_space("robot_0").shape
    rng = np.random.default_rng(0)
    obs_s, info_s = single.reset(seed=0)
    obs_d, info_d = double.reset(seed=0)
    for _ in range(40):
        vec = obs_s["robot_0"]
        assert vec.dtype == np.float32 and not vec.flags.writeable and vec in space
        assert obs_s["robot_1"] is vec
        np.testing.assert_array_equal(vec, obs_d["robot_0"].astype(np.float32))
        assert single.belief.dtype == np.float64
        np.testing.assert_array_equal(single.belief, double.belief)
        assert single.most_likely_state == double.most_likely_state
        assert info_s == info_d
        if not single.agents:
            obs_s, info_s = single.reset()
            obs_d, info_d = double.reset()
            continue
        actions = random_actions(single, rng)
        obs_s, *_, info_s = single.step(actions)
        obs_d, *_, info_d = double.step(actions)


def test_belief_needs_reset():
    wrapped = BeliefStateWrapper(grid_v0.parallel_env())
    with pytest.raises(RuntimeError, match="reset"):
        _ = wrapped.belief


# ---------------------------------------------------------------------- zero likelihood
@pytest.mark.parametrize("factored", [None, False])
def test_zero_likelihood_warns_once_and_restarts(factored):
    env = grid_v0.parallel_env(size=3, max_cycles=50)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        # the sensor is noisy but the filter believes it exact: readings soon contradict it
        stats = run_against_brute(env, 300, seed=2, noise=0.3, filter_noise=0.0, factored=factored)
    zero = [w for w in caught if "zero likelihood" in str(w.message)]
    assert len(zero) == 1 and issubclass(zero[0].category, RuntimeWarning)
    assert stats["worst"] < 1e-9  # the restart matches the brute-force restart rule


def test_zero_likelihood_on_maze_never_nan():
    wrapped = BeliefStateWrapper(
        maze_v0.parallel_env(), sensor_noise=0.4, filter_noise=0.0, output="belief", seed=0
    )
    rng = np.random.default_rng(0)
    with pytest.warns(RuntimeWarning, match="zero likelihood"):
        obs, _ = wrapped.reset(seed=0)
        for _ in range(150):
            if not wrapped.agents:
                obs, _ = wrapped.reset()
            obs, *_ = wrapped.step(random_actions(wrapped, rng))
            assert np.isfinite(obs["robot_0"]).all()
            assert math.isclose(obs["robot_0"].sum(), 1.0)


# ---------------------------------------------------------------------- PettingZoo API
@pytest.mark.parametrize(
    "output,dtype", [("mls", np.float64), ("belief", np.float64), ("belief", np.float32)]
)
@pytest.mark.parametrize("make", [grid_v0.parallel_env, maze_v0.parallel_env, topo_v0.parallel_env])
def test_parallel_api(make, output, dtype):
    wrapped = BeliefStateWrapper(make(), sensor_noise=0.2, output=output, belief_dtype=dtype)
    parallel_api_test(wrapped, num_cycles=60)


# ---------------------------------------------------------------------- seeding
def rollout(env, seed, actions):
    out = []
    obs, infos = env.reset(seed=seed)
    out.append(("reset", obs, infos))
    for act in actions:
        if not env.agents:
            obs, infos = env.reset()
            out.append(("reset", obs, infos))
            continue
        out.append(("step", *env.step(act)))
    return out


def action_list(env, n, seed):
    rng = np.random.default_rng(seed)
    sizes = [env.action_space(a).n for a in env.possible_agents]
    return [
        {a: int(rng.integers(k)) for a, k in zip(env.possible_agents, sizes, strict=True)}
        for _ in range(n)
    ]


@pytest.mark.parametrize("make", [grid_v0.parallel_env, maze_v0.parallel_env])
def test_zero_noise_is_the_base_env(make):
    actions = action_list(make(), 400, seed=7)
    base = rollout(make(max_cycles=30), 11, actions)
    wrapped = rollout(BeliefStateWrapper(make(max_cycles=30), sensor_noise=0.0), 11, actions)
    assert len(base) == len(wrapped)
    for b, w in zip(base, wrapped, strict=True):
        assert b[0] == w[0]
        for agent in b[1]:
            np.testing.assert_array_equal(b[1][agent], w[1][agent])
        if b[0] == "step":
            assert b[2] == w[2] and b[3] == w[3] and b[4] == w[4]
            for agent in b[5]:
                assert b[5][agent].items() <= w[5][agent].items()


def test_sensing_does_not_touch_the_base_stream_and_is_seeded():
    actions = action_list(maze_v0.parallel_env(), 300, seed=3)
    base = rollout(maze_v0.parallel_env(max_cycles=40), 5, actions)
    runs = [
        rollout(BeliefStateWrapper(maze_v0.parallel_env(max_cycles=40), 0.3, seed=s), 5, actions)
        for s in (0, 1)
    ]
    for run in runs:  # the true trajectory is the base env's, whatever the sensor does
        for b, w in zip(base, run, strict=True):
            assert tuple(b[1]["robot_0"].tolist()) == w[-1]["robot_0"]["true_state"]
    # reset(seed=5) re-seeds the sensor: the constructor seed no longer matters
    assert [r[-1]["robot_0"]["sensor"] for r in runs[0]] == [
        r[-1]["robot_0"]["sensor"] for r in runs[1]
    ]
    other = rollout(BeliefStateWrapper(maze_v0.parallel_env(max_cycles=40), 0.3), 6, actions)
    assert [r[-1]["robot_0"]["sensor"] for r in other] != [
        r[-1]["robot_0"]["sensor"] for r in runs[0]
    ]


# ---------------------------------------------------------------------- sensor model
def _tolerance(p: float, n: int) -> float:
    return 5.0 * math.sqrt(p * (1 - p) / n) + 1e-12


@pytest.mark.parametrize(
    "make,state", [(grid_v0.parallel_env, (4, 0)), (maze_v0.parallel_env, None)]
)
def test_sensor_model_frequencies(make, state):
    env = make()
    noise, n = 0.3, 6000
    wrapped = BeliefStateWrapper(env, sensor_noise=noise, seed=0)
    base = env.unwrapped
    motion, world_map = base.world.motion, base.world.map
    if state is None:  # maze: robot_0 in the corridor facing E, robot_1 at its start
        corridor = world_map.resolve((3, 7))
        state = (corridor * 4 + 1, base.world.start_poses[1])
    wrapped.reset(seed=123)
    counts = [dict() for _ in state]
    both_noisy = 0
    for _ in range(n):
        _, infos = wrapped.reset(options={"state": list(state)})
        reading = infos["robot_0"]["sensor"]
        assert infos["robot_0"]["true_state"] == tuple(state)
        for k, z in enumerate(reading):
            counts[k][z] = counts[k].get(z, 0) + 1
        both_noisy += all(z != s for z, s in zip(reading, state, strict=True))
    ppn = motion.poses_per_node
    noisy = []
    for k, pose in enumerate(state):
        node = int(motion.pose_node[pose])
        near = world_map.neighbours(node)
        expected = {pose: 1 - noise} if near else {pose: 1.0}
        for m in near:
            expected[m * ppn + pose % ppn] = noise / len(near)
        assert set(counts[k]) <= set(expected)  # heading read exactly, only neighbours
        for z, p in expected.items():
            assert abs(counts[k].get(z, 0) / n - p) <= _tolerance(p, n), (k, z)
        noisy.append(noise if near else 0.0)
    p_both = noisy[0] * noisy[1]  # independent robots
    assert abs(both_noisy / n - p_both) <= _tolerance(p_both, n)


# ---------------------------------------------------------------------- arguments
@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"sensor_noise": 1.0}, "sensor_noise"),
        ({"sensor_noise": -0.1}, "sensor_noise"),
        ({"sensor_noise": "0.1"}, "sensor_noise"),
        ({"sensor_noise": True}, "sensor_noise"),
        ({"sensor_noise": float("nan")}, "sensor_noise"),
        ({"filter_noise": 1.5}, "filter_noise"),
        ({"output": "probs"}, "output"),
        ({"output": None}, "output"),
        ({"factored": "yes"}, "factored"),
        ({"seed": -1}, "seed"),
        ({"seed": 1.5}, "seed"),
        ({"output": "belief", "belief_dtype": np.int64}, "belief_dtype"),
        ({"output": "belief", "belief_dtype": np.float16}, "belief_dtype"),
        ({"output": "belief", "belief_dtype": None}, "belief_dtype"),
        ({"output": "belief", "belief_dtype": "probabilities"}, "belief_dtype"),
        ({"belief_dtype": np.float32}, "output='belief'"),
    ],
)
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        BeliefStateWrapper(grid_v0.parallel_env(), **kwargs)


class _NoModelEnv(ParallelEnv):
    metadata = {"name": "no_model"}
    possible_agents = ["a"]


def test_env_without_exact_model():
    with pytest.raises(TypeError, match="model, world, joint_state"):
        BeliefStateWrapper(_NoModelEnv())
    with pytest.raises(TypeError, match="ParallelEnv"):
        BeliefStateWrapper(grid_v0.env())
