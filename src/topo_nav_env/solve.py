"""Planning on the exact model: optimal Q-values, optimal joint actions, exact policy values.

Terminal states are absorbing with value 0, so ``Q*(s, a) = R(s, a) + gamma * E[V*(s')]`` with
``V*(terminal) = 0``. Both solvers iterate until the sup-norm error bound
``gamma / (1 - gamma) * |V_{k+1} - V_k|`` is below `tol` (``gamma = 1`` needs a proper policy).
"""

from __future__ import annotations

import weakref

import numpy as np

from topo_nav_env.model import TabularModel

_OPTIMAL_Q: weakref.WeakKeyDictionary[TabularModel, np.ndarray] = weakref.WeakKeyDictionary()


def _converged(delta: float, gamma: float, tol: float) -> bool:
    return delta * (gamma / (1.0 - gamma) if gamma < 1 else 1.0) < tol


def value_iteration(model: TabularModel, tol: float = 1e-9, max_iter: int = 100_000) -> np.ndarray:
    """Q* of the team game, shape (num_states, num_joint_actions)."""
    values = np.zeros(model.num_states)
    rewards = np.where(model.terminal[:, None], 0.0, model.rewards)
    for _ in range(max_iter):
        q = rewards + model.gamma * model.expected_next(values)
        q[model.terminal] = 0.0
        new_values = q.max(axis=1)
        delta = float(np.abs(new_values - values).max())
        values = new_values
        if _converged(delta, model.gamma, tol):
            return rewards + model.gamma * model.expected_next(values) * ~model.terminal[:, None]
    raise RuntimeError(f"value iteration did not converge to tol={tol} in {max_iter} iterations")


def optimal_q(model: TabularModel) -> np.ndarray:
    """`value_iteration(model)` computed once per model (a read-only array)."""
    q = _OPTIMAL_Q.get(model)
    if q is None:
        q = _OPTIMAL_Q[model] = value_iteration(model)
        q.flags.writeable = False
    return q


def optimal_joint_actions(q: np.ndarray, state: int, tol: float = 1e-6) -> np.ndarray:
    """Joint actions within `tol` of the best in `state`."""
    row = np.asarray(q)[state]
    return np.flatnonzero(row >= row.max() - tol)


def evaluate_policy(
    model: TabularModel, policy: np.ndarray, tol: float = 1e-9, max_iter: int = 100_000
) -> np.ndarray:
    """Exact (to `tol`) value V^pi of a policy.

    `policy` is either a deterministic joint action per state, shape (num_states,), or joint-action
    probabilities per state, shape (num_states, num_joint_actions).
    """
    policy = np.asarray(policy)
    if policy.shape == (model.num_states,):
        if not np.issubdtype(policy.dtype, np.integer):
            raise TypeError(
                f"a deterministic policy needs integer joint actions, got {policy.dtype}"
            )
        bad = (policy < 0) | (policy >= model.num_joint_actions)
        if bad.any():
            s = int(np.flatnonzero(bad)[0])
            raise ValueError(
                f"joint action {policy[s]} of state {s} is outside 0..{model.num_joint_actions - 1}"
            )
        probs = np.zeros((model.num_states, model.num_joint_actions))
        probs[np.arange(model.num_states), policy] = 1.0
    elif policy.shape == (model.num_states, model.num_joint_actions):
        probs = policy.astype(float)
        if (probs < 0).any() or not np.allclose(probs.sum(axis=1), 1.0):
            raise ValueError("policy rows must be probabilities summing to 1")
    else:
        raise ValueError(
            f"policy must have shape ({model.num_states},) or "
            f"({model.num_states}, {model.num_joint_actions}), got {policy.shape}"
        )
    rewards = (probs * model.rewards).sum(axis=1)
    rewards[model.terminal] = 0.0
    values = np.zeros(model.num_states)
    for _ in range(max_iter):
        new_values = rewards + model.gamma * (probs * model.expected_next(values)).sum(axis=1)
        new_values[model.terminal] = 0.0
        delta = float(np.abs(new_values - values).max())
        values = new_values
        if _converged(delta, model.gamma, tol):
            return values
    raise RuntimeError(f"policy evaluation did not converge to tol={tol} in {max_iter} iterations")


def greedy_policy(q: np.ndarray) -> np.ndarray:
    """The lowest-index arg-max joint action per state (a centralised optimal policy)."""
    return np.asarray(q).argmax(axis=1)
