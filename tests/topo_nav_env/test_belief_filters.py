"""BeliefStateWrapper's filters behind one interface: the factored filter hands the belief to the
joint filter by one replacement (and a reset brings it back), and the simulation state restores
either filter and continues bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from topo_nav_env import grid_v0
from topo_nav_env.wrappers import BeliefStateWrapper
from topo_nav_env.wrappers.filters import FactoredFilter, JointFilter


def noisy_grid(**kwargs) -> BeliefStateWrapper:
    return BeliefStateWrapper(
        grid_v0.parallel_env(size=2, max_cycles=40), sensor_noise=0.35, seed=0, **kwargs
    )


def random_actions(env, rng) -> dict[str, int]:
    return {a: int(rng.integers(env.action_space(a).n)) for a in env.agents}


def test_the_fallback_is_one_replacement_of_the_filter():
    wrapped = noisy_grid()
    rng = np.random.default_rng(2)
    wrapped.reset(seed=2)
    first = wrapped.belief_filter
    assert isinstance(first, FactoredFilter)
    handovers = mid_episode = episodes = 0
    for _ in range(600):
        if not wrapped.agents:
            wrapped.reset()
            episodes += 1
            assert wrapped.belief_filter is first
            continue
        before = wrapped.belief_filter
        wrapped.step(random_actions(wrapped, rng))
        now = wrapped.belief_filter
        assert (wrapped.get_sim_state()["joint"] is None) == (now is first)
        if now is not before:  # within an episode only factored -> joint
            assert before is first and isinstance(now, JointFilter)
            handovers += 1
            mid_episode += bool(wrapped.agents)
    assert episodes >= 3 and handovers >= 3 and mid_episode >= 1


def fingerprint(wrapped) -> tuple:
    """Everything the wrapper's next steps depend on, as comparable values."""
    held = wrapped.get_sim_state()
    joint = held.pop("joint")
    vals = held.pop("vals")
    return (
        type(wrapped.belief_filter).__name__,
        wrapped.belief.tobytes(),
        None if vals is None else vals.tobytes(),
        None if joint is None else (joint[0].tolist(), joint[1].tobytes()),
        repr(held),
    )


def run(wrapped, actions) -> list[tuple]:
    out = []
    for act in actions:
        if wrapped.agents:
            wrapped.step(act)
        else:
            wrapped.reset()
        out.append(fingerprint(wrapped))
    return out


@pytest.mark.parametrize("factored", [None, False])
def test_sim_state_restores_either_filter_and_continues(factored):
    wrapped = noisy_grid(factored=factored)
    world = wrapped.unwrapped
    rng = np.random.default_rng(5)
    size = wrapped.action_space("robot_0").n
    actions = [{a: int(rng.integers(size)) for a in wrapped.possible_agents} for _ in range(400)]
    wrapped.reset(seed=5)
    kinds = set()
    for start in range(0, 400, 8):
        saved = world.np_random.bit_generator.state, world.get_sim_state(), wrapped.get_sim_state()
        kinds.add(type(wrapped.belief_filter))
        first = run(wrapped, actions[start : start + 8])
        world.np_random.bit_generator.state = saved[0]
        world.set_sim_state(saved[1])
        wrapped.set_sim_state(saved[2])
        assert run(wrapped, actions[start : start + 8]) == first
    assert kinds == ({FactoredFilter, JointFilter} if factored is None else {JointFilter})


def test_a_joint_only_wrapper_refuses_a_factored_state():
    factored, joint = noisy_grid(), noisy_grid(factored=False)
    factored.reset(seed=1)
    joint.reset(seed=1)
    with pytest.raises(ValueError, match="give 'joint'"):
        joint.set_sim_state(factored.get_sim_state())
    with pytest.raises(ValueError, match="one pose per robot"):
        factored.set_sim_state({**factored.get_sim_state(), "readings": (0,)})
    state = factored.get_sim_state()
    with pytest.raises(ValueError, match="vals has shape"):
        factored.set_sim_state({**state, "vals": state["vals"][:, :1]})
