"""`VectorTeamEnv`: many copies of a team game stepped at once from the exact model's arrays.

For throughput users (batch learners, Monte-Carlo evaluation). States, joint actions, rewards and
flags are numpy arrays over the copies; each step draws one uniform per copy and picks the outcome
``o = #{cdf <= u}``, the rule `TeamNavEnv.step` uses. Copies that terminate or truncate are reset
in the same step (their last state is in ``info["final_states"]``).
"""

from __future__ import annotations

import numpy as np
from gymnasium.utils import seeding

from topo_nav_env.checks import check_int
from topo_nav_env.model import TabularModel


class VectorTeamEnv:
    """`num_envs` copies of `model`; truncation after `max_cycles` steps of a copy."""

    def __init__(
        self, model: TabularModel, num_envs: int, max_cycles: int = 200, seed: int | None = None
    ) -> None:
        self.model = model
        self.num_envs = check_int("num_envs", num_envs)
        self.max_cycles = check_int("max_cycles", max_cycles)
        a, o = model.num_joint_actions, model.num_outcomes
        self._cdf = model.next_cdf.reshape(-1, o)
        self._next = model.next_states.reshape(-1).astype(np.int64)
        self._reward = model.next_rewards.reshape(-1)
        self._collision = model.next_collisions.reshape(-1)
        self._num_actions, self._num_outcomes = a, o
        self._initial_cdf = np.cumsum(model.initial)
        self._initial_cdf[-1] = 1.0
        self.np_random, _ = seeding.np_random(seed)
        # copies start from the initial distribution (not from joint state 0) even before reset()
        self.states = self._initial_states(self.num_envs)
        self.cycles = np.zeros(self.num_envs, dtype=np.int64)

    def _initial_states(self, count: int) -> np.ndarray:
        u = self.np_random.random(count)
        return np.searchsorted(self._initial_cdf, u, side="right")

    def reset(self, seed: int | None = None) -> np.ndarray:
        """Reset every copy; returns the joint state index of each."""
        if seed is not None:
            self.np_random, _ = seeding.np_random(seed)
        self.states = self._initial_states(self.num_envs)
        self.cycles[:] = 0
        return self.states.copy()

    def step(
        self, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        """Step every copy by its joint action index (shape (num_envs,)) or per-robot actions
        (shape (num_envs, num_robots)). Returns states, rewards, terminated, truncated, info."""
        actions = np.asarray(actions)
        if actions.ndim == 2:
            actions = np.asarray(self.model.encode_actions(actions))  # an array for 2-D input
        if actions.shape != (self.num_envs,):
            raise ValueError(
                f"actions must have shape ({self.num_envs},) or ({self.num_envs}, "
                f"{self.model.num_robots}), got {np.shape(actions)}"
            )
        if not np.issubdtype(actions.dtype, np.integer):
            raise TypeError(f"actions must be integers, got dtype {actions.dtype}")
        if actions.min() < 0 or actions.max() >= self._num_actions:
            bad = int(np.flatnonzero((actions < 0) | (actions >= self._num_actions))[0])
            raise ValueError(
                f"joint action {actions[bad]} of copy {bad} is outside 0..{self._num_actions - 1}"
            )
        rows = self.states * self._num_actions + actions
        u = self.np_random.random(self.num_envs)
        outcome = (self._cdf[rows] <= u[:, None]).sum(axis=1)
        flat = rows * self._num_outcomes + outcome
        final = self._next[flat]
        rewards = self._reward[flat]
        terminated = self.model.terminal[final]
        self.cycles += 1
        truncated = ~terminated & (self.cycles >= self.max_cycles)
        done = terminated | truncated
        states = final.copy()
        if done.any():
            states[done] = self._initial_states(int(done.sum()))
            self.cycles[done] = 0
        self.states = states
        info = {"final_states": final, "collisions": self._collision[flat]}
        return states.copy(), rewards, terminated, truncated, info
