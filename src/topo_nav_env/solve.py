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


def converged(delta: float, gamma: float, tol: float) -> bool:
    """Whether the sup-norm error bound of an iteration whose values moved by `delta` is below
    `tol` (the module docstring's rule; `topo_nav_env.factored` uses it too)."""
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
        if converged(delta, model.gamma, tol):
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


def check_deterministic_policy(policy, num_states: int, num_joint_actions: int) -> np.ndarray:
    """`policy` as an array when it is one joint action in 0..num_joint_actions-1 per state,
    else a TypeError or ValueError naming the dtype, shape or state."""
    policy = np.asarray(policy)
    if policy.shape != (num_states,):
        raise ValueError(f"policy must have shape ({num_states},), got {policy.shape}")
    if not np.issubdtype(policy.dtype, np.integer):
        raise TypeError(f"a deterministic policy needs integer joint actions, got {policy.dtype}")
    bad = (policy < 0) | (policy >= num_joint_actions)
    if bad.any():
        s = int(np.flatnonzero(bad)[0])
        raise ValueError(
            f"joint action {policy[s]} of state {s} is outside 0..{num_joint_actions - 1}"
        )
    return policy


def evaluate_policy(
    model: TabularModel,
    policy: np.ndarray,
    tol: float = 1e-9,
    max_iter: int = 100_000,
    states: np.ndarray | None = None,
) -> np.ndarray:
    """Exact (to `tol`) value V^pi of a policy.

    `policy` is either a deterministic joint action per state, shape (num_states,), or joint-action
    probabilities per state, shape (num_states, num_joint_actions). With `states` (a set closed
    under a deterministic policy, as `tabulate_policy` returns) only those states are evaluated;
    the others are NaN.
    """
    policy = np.asarray(policy)
    if states is not None:
        return _evaluate_on(model, policy, states, tol, max_iter)
    if policy.shape == (model.num_states,):
        check_deterministic_policy(policy, model.num_states, model.num_joint_actions)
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

    def backup(values: np.ndarray) -> np.ndarray:
        new_values = rewards + model.gamma * (probs * model.expected_next(values)).sum(axis=1)
        new_values[model.terminal] = 0.0
        return new_values

    return fixed_point(backup, model.num_states, model.gamma, tol, max_iter)


def fixed_point(backup, size: int, gamma: float, tol: float, max_iter: int) -> np.ndarray:
    """Iterate the policy-evaluation `backup` from zeros until the error bound is below `tol`."""
    values = np.zeros(size)
    for _ in range(max_iter):
        new_values = backup(values)
        delta = float(np.abs(new_values - values).max())
        values = new_values
        if converged(delta, gamma, tol):
            return values
    raise RuntimeError(f"policy evaluation did not converge to tol={tol} in {max_iter} iterations")


def _evaluate_on(model, policy, states, tol: float, max_iter: int) -> np.ndarray:
    states, successors, probs, _ = _policy_chain(model, policy, states)
    actions = policy[states]
    rewards = (probs * model.next_rewards[states, actions]).sum(axis=1)

    def backup(values: np.ndarray) -> np.ndarray:
        return rewards + model.gamma * (probs * values[successors]).sum(axis=1)

    out = np.full(model.num_states, np.nan)
    out[states] = fixed_point(backup, len(states), model.gamma, tol, max_iter)
    return out


def greedy_policy(q: np.ndarray) -> np.ndarray:
    """The lowest-index arg-max joint action per state (a centralised optimal policy)."""
    return np.asarray(q).argmax(axis=1)


def tabulate_policy(
    model: TabularModel, choose, max_states: int | None = None
) -> tuple[np.ndarray, np.ndarray] | None:
    """A deterministic policy's table on the states it can reach from the start.

    `choose(state) -> joint action` is called once per non-terminal state reachable from the
    initial distribution under the policy itself. Returns ``(policy, states)``: the table (0 where
    not reached) and the sorted reached states, a set closed under the policy, so
    ``evaluate_policy(model, policy, states=states)`` is its exact value; or None when more than
    `max_states` states are reached (a policy that wanders is not worth tabulating in full).
    """
    policy = np.zeros(model.num_states, dtype=np.int64)
    seen = set(np.flatnonzero(model.initial > 0).tolist())
    stack = list(seen)
    while stack:
        if max_states is not None and len(seen) > max_states:
            return None
        s = stack.pop()
        if model.terminal[s]:
            continue
        a = choose(s)
        if not 0 <= a < model.num_joint_actions:
            raise ValueError(
                f"choose({s}) returned {a!r}, not a joint action in 0..{model.num_joint_actions - 1}"
            )
        policy[s] = a
        for s2 in model.next_states[s, a][model.next_probs[s, a] > 0].tolist():
            if s2 not in seen:
                seen.add(s2)
                stack.append(s2)
    return policy, np.array(sorted(seen), dtype=np.int64)


def _policy_chain(model: TabularModel, policy: np.ndarray, states: np.ndarray | None):
    """(states, successor positions, probabilities, collision flags) of a deterministic policy,
    over all states or over a closed subset (successors as positions in `states`)."""
    policy = np.asarray(policy)
    if policy.shape != (model.num_states,) or not np.issubdtype(policy.dtype, np.integer):
        raise ValueError(
            f"policy must be integer joint actions of shape ({model.num_states},), got "
            f"{policy.dtype} {policy.shape}"
        )
    states = np.arange(model.num_states) if states is None else np.asarray(states)
    actions = policy[states]
    position = np.full(model.num_states, -1, dtype=np.int64)
    position[states] = np.arange(len(states))
    probs = np.where(model.terminal[states, None], 0.0, model.next_probs[states, actions])
    successors = position[model.next_states[states, actions]]
    leaks = (successors < 0) & (probs > 0)
    if leaks.any():
        s = int(states[np.flatnonzero(leaks.any(axis=1))[0]])
        raise ValueError(f"states is not closed under the policy: state {s} leaves it")
    successors = np.maximum(successors, 0)
    return states, successors, probs, model.next_collisions[states, actions]


def success_probability(
    model: TabularModel, policy: np.ndarray, horizon: int, states: np.ndarray | None = None
) -> np.ndarray:
    """Exact probability, per state, that a deterministic policy reaches a terminal state
    within `horizon` steps with no collision on the way (NaN outside `states`)."""
    states, successors, probs, collisions = _policy_chain(model, policy, states)
    safe = probs * ~collisions.astype(bool)
    terminal = model.terminal[states]
    success = terminal.astype(float)
    for _ in range(horizon):
        success = np.where(terminal, 1.0, (safe * success[successors]).sum(axis=1))
    out = np.full(model.num_states, np.nan)
    out[states] = success
    return out
