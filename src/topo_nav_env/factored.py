"""Exact planning without the joint model: value iteration through the per-robot motion tables.

A topo_nav world's robots move independently by one `MotionModel`; only the reward couples them.
So ``Q(s, a) = E[U(s') | s, a] + C(s, a)`` where ``U(s') = gamma * V(s') + goal_reward *
[s' at the goals] + collision_reward * [two robots share a node in s'] + step_reward`` (the rule
of `topo_nav_env.rules.TeamRules`) depends on the next state alone and ``C(s, a)``, nonzero
only with ``swap_collision``, is ``collision_reward`` times the probability that two robots trade
nodes while no two end on one node. ``E[U(s') | s, a]`` is contracted one robot at a time
(robots N-1 .. 1 per pose of robot 0, then robot 0 per block of states), ``C`` is enumerated
once over the few rows where a trade can happen and kept sparse. Terminal states are absorbing
with value 0. Memory: the partial contraction ``W1`` (num_states x num_actions^(N-1) floats) and
one block of Q rows (num_states / num_poses x num_joint_actions), see `factored_bytes`; for 4
robots on `warehouse_v0` about 1.5 GB against 400 GiB for the dense model.

The solvers match `topo_nav_env.solve` on the dense model (same convergence rule, values equal to
rounding). ``backend="numba"`` runs the contraction compiled (the ``[fast]`` extra) with the same
floats as ``backend="numpy"``; None picks numba when it is importable.
"""

from __future__ import annotations

import functools
import math
import weakref
from collections import OrderedDict
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from functools import cached_property, reduce
from itertools import combinations, product
from typing import Any

import numpy as np

from topo_nav_env.model import check_budget, count_text, decode_index, encode_index
from topo_nav_env.motion import MotionModel
from topo_nav_env.rules import TeamRules
from topo_nav_env.solve import check_deterministic_policy, converged, fixed_point

BACKENDS = ("numpy", "numba")
SMALL_SLAB = 1 << 14  # numpy contracts slabs of x smaller than this all at once
BATCH_ROWS = 1 << 18  # (state, joint action) rows enumerated outcome by outcome at once
_CACHED_GAMES = 4  # the most recent worlds' games (and V*, once solved) are kept
_GAMES: OrderedDict[tuple, FactoredGame] = OrderedDict()
_VALUES: weakref.WeakKeyDictionary[FactoredGame, np.ndarray] = weakref.WeakKeyDictionary()


@dataclass(frozen=True, eq=False)
class FactoredGame:
    """The team game of a topo_nav world as its factors: one motion table for every robot, the
    goal nodes, the reward rule and the discount (`of` reads them from an env)."""

    motion: MotionModel
    num_robots: int
    goal_nodes: tuple[int, ...]
    start_poses: tuple[int, ...]
    rules: TeamRules
    gamma: float

    @classmethod
    def of(cls, env: Any) -> FactoredGame:
        """The game of a topo_nav env (`TeamNavEnv`, under any wrappers), shared by the envs of
        one world (the `_CACHED_GAMES` most recent are kept, keyed like the dense models)."""
        base = getattr(env, "unwrapped", env)
        world = getattr(base, "world", None)
        rules = getattr(base, "rules", None)
        if world is None or not isinstance(rules, TeamRules):
            raise TypeError(f"expected a topo_nav world (TeamNavEnv), got {type(base).__name__}")
        key = (world.key, rules, base.gamma)
        game = _GAMES.get(key)
        if game is None:
            game = _GAMES[key] = cls(
                world.motion,
                len(world.start_poses),
                tuple(int(g) for g in world.goal_nodes),
                tuple(int(p) for p in world.start_poses),
                rules,
                base.gamma,
            )
            while len(_GAMES) > _CACHED_GAMES:
                _GAMES.popitem(last=False)
        _GAMES.move_to_end(key)
        return game

    # ------------------------------------------------------------------ sizes
    @property
    def num_poses(self) -> int:
        return self.motion.num_poses

    @property
    def num_actions(self) -> int:
        return self.motion.num_actions

    @property
    def num_states(self) -> int:
        return self.num_poses**self.num_robots

    @property
    def num_joint_actions(self) -> int:
        return self.num_actions**self.num_robots

    @property
    def block(self) -> int:
        """States per pose of robot 0 (one block of Q rows)."""
        return self.num_poses ** (self.num_robots - 1)

    @property
    def strides(self) -> np.ndarray:
        """Each robot's share of the joint state index (robot 0 most significant)."""
        return self.num_poses ** np.arange(self.num_robots - 1, -1, -1)

    @property
    def start_state(self) -> int:
        return encode_index(np.asarray(self.start_poses), (self.num_poses,) * self.num_robots)

    def describe(self) -> str:
        return (
            f"{self.num_robots} robots ({count_text(self.num_states)} joint states x "
            f"{count_text(self.num_joint_actions)} joint actions) solved by factored value "
            "iteration"
        )

    # ------------------------------------------------------------------ per next state
    def _node_axes(self) -> list[np.ndarray]:
        """Each robot's node, as an array along that robot's pose axis of the joint states."""
        n, node = self.num_robots, self.motion.pose_node
        return [node.reshape((-1,) + (1,) * (n - 1 - k)) for k in range(n)]

    @cached_property
    def terminal(self) -> np.ndarray:
        """Every robot at its goal node, per joint state."""
        nodes = self._node_axes()
        at_goal = reduce(np.logical_and, [nodes[k] == g for k, g in enumerate(self.goal_nodes)])
        return np.broadcast_to(at_goal, (self.num_poses,) * self.num_robots).reshape(-1)

    @cached_property
    def next_state_reward(self) -> np.ndarray:
        """The reward of entering each joint state: the goal reward at the goals, the collision
        reward where two robots share a node, the step reward (the part of R that depends on s'
        alone)."""
        nodes = self._node_axes()
        pairs = combinations(range(self.num_robots), 2)
        shared = reduce(np.logical_or, [nodes[i] == nodes[j] for i, j in pairs])
        shared = np.broadcast_to(shared, (self.num_poses,) * self.num_robots).reshape(-1)
        rules = self.rules
        reward = np.where(self.terminal, rules.goal_reward, 0.0)
        reward += np.where(shared, rules.collision_reward, 0.0)
        if rules.step_reward:
            reward += rules.step_reward
        return reward

    # ------------------------------------------------------------------ joint rows one by one
    def _outcomes(self, poses: np.ndarray, actions: np.ndarray) -> Iterator[tuple]:
        """Per combination of the robots' outcome columns (robot 0 most significant) that some
        row reaches: each row's probability, next poses and next nodes (rows: poses and actions
        of shape (B, N))."""
        m = self.motion
        for column in product(range(m.next_pose.shape[2]), repeat=self.num_robots):
            prob = np.ones(len(poses))
            there = np.empty_like(poses)
            for k, o in enumerate(column):
                prob *= m.prob[poses[:, k], actions[:, k], o]
                there[:, k] = m.next_pose[poses[:, k], actions[:, k], o]
            if prob.any():
                yield prob, there, m.pose_node[there]

    def _collisions(self, here: np.ndarray, nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per row: two robots end on one node; two robots trade nodes (`here` -> `nodes`)."""
        shared = np.zeros(len(here), dtype=bool)
        swapped = np.zeros(len(here), dtype=bool)
        for i, j in combinations(range(self.num_robots), 2):
            shared |= nodes[:, i] == nodes[:, j]
            swapped |= (
                (here[:, i] == nodes[:, j])
                & (here[:, j] == nodes[:, i])
                & (here[:, i] != nodes[:, i])
            )
        return shared, swapped

    def _transitions(self, poses: np.ndarray, actions: np.ndarray) -> Iterator[tuple]:
        """The rows' transitions as the dense model has them: per outcome combination, the
        probability, next state and reward of each row; a terminal row stays, reward 0."""
        here = self.motion.pose_node[poses]
        strides = self.strides
        state = poses @ strides
        terminal = self.terminal[state]
        codes = np.array(self.rules.code_rewards)
        stay = terminal.astype(float)  # a terminal row's one outcome, on the first combination
        for prob, there, nodes in self._outcomes(poses, actions):
            shared, swapped = self._collisions(here, nodes)
            collision = shared | swapped if self.rules.swap_collision else shared
            goal = (nodes == np.asarray(self.goal_nodes)).all(axis=1)
            reward = np.where(terminal, 0.0, codes[collision + 2 * goal])
            yield np.where(terminal, stay, prob), np.where(terminal, state, there @ strides), reward
            stay = np.zeros(len(poses))

    def _rows_of(self, states: np.ndarray) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """Batches of (poses, actions) of every (state, joint action) row of `states`."""
        pose_counts = (self.num_poses,) * self.num_robots
        joint = decode_index(
            np.arange(self.num_joint_actions), (self.num_actions,) * self.num_robots
        )
        per_batch = max(BATCH_ROWS // self.num_joint_actions, 1)
        for start in range(0, len(states), per_batch):
            poses = decode_index(states[start : start + per_batch], pose_counts)
            yield (
                np.repeat(poses, self.num_joint_actions, axis=0),
                np.tile(joint, (len(poses), 1)),
            )

    # ------------------------------------------------------------------ the trade correction
    @cached_property
    def swap_correction(self) -> tuple[np.ndarray, np.ndarray]:
        """(flat rows ``state * num_joint_actions + joint action``, sorted; values) of C(s, a),
        the collision reward of two robots trading nodes while none share one."""
        if not self.rules.swap_collision:
            return np.zeros(0, dtype=np.int64), np.zeros(0)
        rows = np.sort(np.concatenate(list(self._swap_candidates())))
        rows = rows[np.concatenate([[True], rows[1:] != rows[:-1]])]  # (np.unique hashes: slow)
        rows = rows[~self.terminal[rows // self.num_joint_actions]]
        values = np.empty(len(rows))
        n, m = self.num_robots, self.motion
        counts, joint = (self.num_poses,) * n, (self.num_actions,) * n
        width = m.next_pose.shape[2]
        per_batch = max(BATCH_ROWS // width**n, 1)
        for start in range(0, len(rows), per_batch):
            state, action = np.divmod(rows[start : start + per_batch], self.num_joint_actions)
            poses, actions = decode_index(state, counts), decode_index(action, joint)
            # each robot's outcomes along its own axis of (rows, outcome of 0, .., of N-1)
            axes = [(-1,) + (1,) * k + (width,) + (1,) * (n - 1 - k) for k in range(n)]
            probs = [m.prob[poses[:, k], actions[:, k]].reshape(axes[k]) for k in range(n)]
            nodes = [
                m.pose_node[m.next_pose[poses[:, k], actions[:, k]]].reshape(axes[k])
                for k in range(n)
            ]
            here = [m.pose_node[poses[:, k]].reshape((-1,) + (1,) * n) for k in range(n)]
            prob = np.ones((len(poses),) + (1,) * n)
            for p in probs:
                prob = prob * p
            shared = swapped = np.zeros((1,) * (n + 1), dtype=bool)
            for i, j in combinations(range(n), 2):
                shared = shared | (nodes[i] == nodes[j])
                swapped = swapped | (
                    (here[i] == nodes[j]) & (here[j] == nodes[i]) & (here[i] != nodes[i])
                )
            hits = np.where(swapped & ~shared, prob, 0.0).reshape(len(poses), -1)
            total = np.zeros(len(poses))
            for column in hits.T:  # summed in outcome order
                total += column
            values[start : start + len(poses)] = self.rules.collision_reward * total
        keep = values != 0
        return rows[keep], values[keep]

    def _may_swap(self) -> np.ndarray:
        """``[p, a, q, b]``: a robot at pose p doing a and one at q doing b may trade nodes."""
        m = self.motion
        reach = np.zeros((m.num_poses, m.num_actions, int(m.pose_node.max()) + 1), dtype=bool)
        p, a, o = np.nonzero(m.prob > 0)
        reach[p, a, m.pose_node[m.next_pose[p, a, o]]] = True
        node = m.pose_node
        to_other = reach[:, :, node]  # [p, a, q]: from p, a reaches q's node
        back = to_other.transpose(2, 0, 1)[:, None, :, :]  # [p, ., q, b]: from q, b reaches p's
        apart = (node[:, None] != node[None, :])[:, None, :, None]
        return to_other[:, :, :, None] & back & apart

    def _swap_candidates(self) -> Iterator[np.ndarray]:
        """Flat rows where some pair of robots may trade nodes (duplicates included)."""
        n, P, A = self.num_robots, self.num_poses, self.num_actions
        pairs = np.argwhere(self._may_swap())  # (K, 4): p, a, q, b
        others = np.indices((P, A) * (n - 2)).reshape(2 * (n - 2), (P * A) ** (n - 2)).T
        for i, j in combinations(range(n), 2):
            rest = [k for k in range(n) if k not in (i, j)]
            poses = np.empty((len(pairs), len(others), n), dtype=np.int64)
            actions = np.empty_like(poses)
            poses[:, :, i], actions[:, :, i] = pairs[:, None, 0], pairs[:, None, 1]
            poses[:, :, j], actions[:, :, j] = pairs[:, None, 2], pairs[:, None, 3]
            for r, k in enumerate(rest):
                poses[:, :, k], actions[:, :, k] = (
                    others[None, :, 2 * r],
                    others[None, :, 2 * r + 1],
                )
            state = poses.reshape(-1, n) @ (P ** np.arange(n - 1, -1, -1))
            joint = actions.reshape(-1, n) @ (A ** np.arange(n - 1, -1, -1))
            yield state * self.num_joint_actions + joint


def factored_bytes(game: FactoredGame) -> int:
    """Estimated peak memory of `factored_value_iteration` and `factored_optimal_mask` (all
    states: plus the mask itself) on `game`, in bytes (a Python int: nothing is allocated)."""
    n, P, A = game.num_robots, game.num_poses, game.num_actions
    states, rest_actions = P**n, A ** (n - 1)
    vectors = 5 * 8 * states  # values, new values, U, the next-state reward, terminal and temps
    w1 = 8 * states * rest_actions
    block = 2 * 8 * (states // P) * A**n  # numpy: a block of Q rows and a scratch slab
    candidates = per_pair = 0
    if game.rules.swap_collision:  # rows where a pair may trade nodes (the pair table's count)
        per_pair = int(game._may_swap().sum()) * (P * A) ** (n - 2)
        candidates = per_pair * math.comb(n, 2)
    kept = 16 * candidates  # the trade corrections (row, value): at most one per candidate
    building = 16 * candidates + 16 * n * per_pair  # all candidates sorted; one pair's rows
    batch = 64 * n * min(BATCH_ROWS, states * A**n)  # one batch of enumerated rows
    return vectors + w1 + kept + max(block, building, batch)


# ---------------------------------------------------------------------- the contraction
def _contract_numpy(x: np.ndarray, nxt: np.ndarray, prob: np.ndarray, out: np.ndarray) -> None:
    """``out[l, p, r, a, c] = sum_o prob[p, a, o] * x[l, nxt[p, a, o], r, c]`` for x (L, P', R, C),
    motion rows nxt, prob (P, A, O) and out (L, P, R, A, C), summed in outcome order: all rows
    at once for small slabs ``x[:, p']``, row by row for big ones (no big temporaries)."""
    if x[:, 0].size < SMALL_SLAB:
        total = x[:, nxt[:, :, 0]] * prob[None, :, :, 0, None, None]
        for o in range(1, nxt.shape[2]):
            total += x[:, nxt[:, :, o]] * prob[None, :, :, o, None, None]
        out[...] = total.transpose(0, 1, 3, 2, 4)
        return
    scratch = np.empty_like(x[:, 0])
    for p in range(nxt.shape[0]):
        for a in range(nxt.shape[1]):
            dst = out[:, p, :, a]
            np.multiply(x[:, nxt[p, a, 0]], prob[p, a, 0], out=dst)
            for o in range(1, nxt.shape[2]):
                np.multiply(x[:, nxt[p, a, o]], prob[p, a, o], out=scratch)
                dst += scratch


def _contract_loops(x, nxt, prob, out):  # pragma: no cover - compiled by numba
    """`_contract_numpy` as loops (the same floats; outcomes of probability 0 add nothing)."""
    num_left, _, num_rest, num_cols = x.shape
    num_rows, num_acts, num_outcomes = nxt.shape
    for left in range(num_left):
        for p in range(num_rows):
            for r in range(num_rest):
                for a in range(num_acts):
                    dst = out[left, p, r, a]
                    dst[:] = 0.0
                    for o in range(num_outcomes):
                        weight = prob[p, a, o]
                        if weight != 0.0:
                            src = x[left, nxt[p, a, o], r]
                            for c in range(num_cols):
                                dst[c] += weight * src[c]


def _block_max_loops(w1, nxt, prob, p, rows, corrections, terminal, out):  # pragma: no cover
    """max_a Q(s, a) of the block of robot 0's pose `p` (`_q_blocks` then the max, without
    storing the block): robot 0 contracted, plus the sorted `corrections` at `rows` (flat in
    the block), 0 on `terminal` states."""
    _, num_rest, num_cols = w1.shape
    num_acts, num_outcomes = nxt.shape[1], nxt.shape[2]
    q = np.empty(num_cols)
    k = 0
    for r in range(num_rest):
        if terminal[r]:
            out[r] = 0.0
            continue
        best = -np.inf
        for a in range(num_acts):
            q[:] = 0.0
            for o in range(num_outcomes):
                weight = prob[p, a, o]
                if weight != 0.0:
                    src = w1[nxt[p, a, o], r]
                    for c in range(num_cols):
                        q[c] += weight * src[c]
            flat = (r * num_acts + a) * num_cols
            while k < len(rows) and rows[k] < flat + num_cols:
                q[rows[k] - flat] += corrections[k]
                k += 1
            best = max(best, q.max())
        out[r] = best


@functools.cache
def _compiled() -> tuple[Any, Any] | None:
    """The compiled contraction and block maximum, or None without numba (imported on first
    use: listing a world's sizes needs no compiler)."""
    try:
        from numba import njit
    except ImportError:  # the [fast] extra is optional
        return None
    return (
        njit(cache=True, boundscheck=False)(_contract_loops),
        njit(cache=True, boundscheck=False)(_block_max_loops),
    )


def _check_backend(backend: str | None) -> str:
    if backend is None:
        return "numpy" if _compiled() is None else "numba"
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS} or None, got {backend!r}")
    if backend == "numba" and _compiled() is None:
        raise ImportError('backend="numba" needs numba: pip install "topo-nav[fast]"')
    return backend


def _contract(backend: str, x: np.ndarray, nxt: np.ndarray, prob: np.ndarray, out) -> None:
    if backend == "numba":
        compiled = _compiled()
        assert compiled is not None  # checked by _check_backend
        compiled[0](x, nxt, prob, out)
    else:
        _contract_numpy(x, nxt, prob, out)


def _tables(game: FactoredGame) -> tuple[np.ndarray, np.ndarray]:
    m = game.motion
    return np.ascontiguousarray(m.next_pose, dtype=np.int64), np.ascontiguousarray(m.prob)


class _Partial:
    """``W1[p0', s1.., a1..] = E[U(p0', s1'..) | s1.., a1..]`` of given values: robots N-1 .. 1
    contracted for each next pose of robot 0, shape (num_poses, states per pose of robot 0,
    A^(N-1)); the buffers are allocated once and reused from call to call."""

    def __init__(self, game: FactoredGame, backend: str) -> None:
        n, P, A = game.num_robots, game.num_poses, game.num_actions
        self.game, self.backend = game, backend
        self.shapes = [
            (P ** (k - 1), P, P ** (n - 1 - k), A ** (n - 1 - k)) for k in range(n - 1, 0, -1)
        ]
        self.buffers = [
            np.empty((left, P, rest, A, cols)) for left, _, rest, cols in self.shapes[:-1]
        ]
        self.w1 = np.empty((P, game.block, A ** (n - 1)))

    def __call__(self, values: np.ndarray) -> np.ndarray:
        game, (left, P, rest, cols) = self.game, self.shapes[-1]
        nxt, prob = _tables(game)
        u = (game.gamma * values + game.next_state_reward).reshape(P, game.block)
        for p in range(P):
            x = u[p]
            targets = [*self.buffers, self.w1[p].reshape(left, P, rest, game.num_actions, cols)]
            for shape, target in zip(self.shapes, targets, strict=True):
                _contract(self.backend, x.reshape(shape), nxt, prob, target)
                x = target
        return self.w1


def _block_rows(game: FactoredGame) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The trade corrections split by block (rows flat within their block)."""
    rows, corrections = game.swap_correction
    size = game.block * game.num_joint_actions
    bounds = np.searchsorted(rows, np.arange(game.num_poses + 1) * size)
    spans = list(zip(bounds[:-1], bounds[1:], strict=True))
    return [rows[lo:hi] - p * size for p, (lo, hi) in enumerate(spans)], [
        corrections[lo:hi] for lo, hi in spans
    ]


def _q_blocks(game: FactoredGame, values: np.ndarray, backend: str) -> Iterator[np.ndarray]:
    """Q(s, a) = E[U(s') | s, a] + C(s, a) (0 on terminal s), one block of states per pose of
    robot 0 in state order: arrays (states per pose of robot 0, num_joint_actions), reused."""
    w1 = _Partial(game, backend)(values)
    nxt, prob = _tables(game)
    rows, corrections = _block_rows(game)
    q = np.empty((game.block, game.num_joint_actions))
    target = q.reshape(1, 1, game.block, game.num_actions, -1)
    for p in range(game.num_poses):
        _contract(backend, w1[None], nxt[p : p + 1], prob[p : p + 1], target)
        q.reshape(-1)[rows[p]] += corrections[p]
        q[game.terminal[p * game.block : (p + 1) * game.block]] = 0.0
        yield q


def _bellman(game: FactoredGame, backend: str) -> Callable[[np.ndarray], np.ndarray]:
    """``values -> max_a Q(s, a)`` for every state (its buffers allocated once)."""
    if backend == "numpy":
        return lambda values: np.concatenate(
            [q.max(axis=1) for q in _q_blocks(game, values, backend)]
        )
    compiled = _compiled()
    assert compiled is not None  # checked by _check_backend
    partial = _Partial(game, backend)
    nxt, prob = _tables(game)
    rows, corrections = _block_rows(game)
    terminal = game.terminal.reshape(game.num_poses, game.block)

    def backup(values: np.ndarray) -> np.ndarray:
        w1 = partial(values)
        out = np.empty((game.num_poses, game.block))
        for p in range(game.num_poses):
            compiled[1](w1, nxt, prob, p, rows[p], corrections[p], terminal[p], out[p])
        return out.reshape(-1)

    return backup


def _check_values(game: FactoredGame, values) -> np.ndarray:
    values = np.asarray(values, dtype=float)
    if values.shape != (game.num_states,):
        raise ValueError(f"values must have shape ({game.num_states},), got {values.shape}")
    return values


def _check_states(game: FactoredGame, states) -> np.ndarray:
    states = np.asarray(states)
    if states.ndim != 1 or not np.issubdtype(states.dtype, np.integer):
        raise ValueError(f"states must be a 1-D array of joint state indices, got {states!r}")
    bad = (states < 0) | (states >= game.num_states)
    if bad.any():
        raise ValueError(
            f"state {states[bad][0]} is outside the joint states 0..{game.num_states - 1}"
        )
    return states.astype(np.int64)


# ---------------------------------------------------------------------- the solvers
def factored_value_iteration(
    env: Any,
    tol: float = 1e-9,
    max_iter: int = 100_000,
    *,
    backend: str | None = None,
    budget_bytes: int | None = None,
) -> np.ndarray:
    """V* of a topo_nav world, shape (num_states,), without its dense model.

    Iterates ``V <- max_a Q(s, a)`` from zeros until ``gamma / (1 - gamma) * |V_{k+1} - V_k|``
    is below `tol` (the rule of `topo_nav_env.solve.value_iteration`). Raises
    `topo_nav_env.model.ModelTooLargeError` before allocating when `factored_bytes` exceeds
    `budget_bytes` (None: half the available memory, as for the dense model).
    """
    game = FactoredGame.of(env)
    backend = _check_backend(backend)
    check_budget(factored_bytes(game), budget_bytes, game.describe())
    backup = _bellman(game, backend)
    values = np.zeros(game.num_states)
    for _ in range(max_iter):
        new_values = backup(values)
        delta = float(np.abs(new_values - values).max())
        values = new_values
        if converged(delta, game.gamma, tol):
            return values
    raise RuntimeError(f"value iteration did not converge to tol={tol} in {max_iter} iterations")


def optimal_values(env: Any) -> np.ndarray:
    """`factored_value_iteration(env)` within the env's ``model_budget_bytes``, computed once per
    world while its game is cached (a read-only array)."""
    game = FactoredGame.of(env)
    values = _VALUES.get(game)
    if values is None:
        budget = env.unwrapped.model_budget_bytes
        values = _VALUES[game] = factored_value_iteration(env, budget_bytes=budget)
        values.flags.writeable = False
    return values


def factored_q_rows(env: Any, values, states) -> np.ndarray:
    """Q rows ``R(s, a) + gamma * E[values(s') | s, a]`` of the joint `states` (0 on terminal
    states), shape (len(states), num_joint_actions), enumerated outcome by outcome."""
    game = FactoredGame.of(env)
    values, states = _check_values(game, values), _check_states(game, states)
    out = np.empty(len(states) * game.num_joint_actions)
    start = 0
    for poses, actions in game._rows_of(states):
        rewards = np.zeros(len(poses))
        expected = np.zeros(len(poses))
        for prob, next_state, reward in game._transitions(poses, actions):
            rewards += prob * reward
            expected += prob * values[next_state]
        q = rewards + game.gamma * expected
        q[game.terminal[poses @ game.strides]] = 0.0
        out[start : start + len(q)] = q
        start += len(q)
    return out.reshape(len(states), game.num_joint_actions)


def factored_optimal_mask(
    env: Any, values, states=None, tol: float = 1e-6, *, backend: str | None = None
) -> np.ndarray:
    """``mask[i, a]``: joint action a is within `tol` of the best in ``states[i]`` under the Q of
    `values` (V*: `optimal_values`). For all states when `states` is None (num_states x
    num_joint_actions bools: 533 MB for 4 robots on the warehouse; pass a subset for less)."""
    game = FactoredGame.of(env)
    values = _check_values(game, values)
    if states is None:  # filled block by block (one mask in memory, not the blocks and it)
        mask = np.empty((game.num_states, game.num_joint_actions), dtype=bool)
        for rows, q in zip(
            mask.reshape(game.num_poses, game.block, -1),
            _q_blocks(game, values, _check_backend(backend)),
            strict=True,
        ):
            np.greater_equal(q, q.max(axis=1, keepdims=True) - tol, out=rows)
        return mask
    q = factored_q_rows(env, values, states)
    return q >= q.max(axis=1, keepdims=True) - tol


def _padded(columns: list[np.ndarray], width: int, fill) -> np.ndarray:
    """The columns side by side, `fill` up to `width`."""
    out = np.full((len(columns[0]), width), fill, dtype=columns[0].dtype)
    out[:, : len(columns)] = np.stack(columns, axis=1)
    return out


def factored_evaluate_policy(
    env: Any,
    policy,
    tol: float = 1e-9,
    max_iter: int = 100_000,
    states=None,
) -> np.ndarray:
    """Exact (to `tol`) V^pi of a deterministic joint policy (a joint action per state, shape
    (num_states,)), as `topo_nav_env.solve.evaluate_policy`: with `states` (a set closed under
    the policy) only those are evaluated, the others are NaN."""
    game = FactoredGame.of(env)
    policy = check_deterministic_policy(policy, game.num_states, game.num_joint_actions)
    subset = states is not None
    states = _check_states(game, states) if subset else np.arange(game.num_states)
    counts = (game.num_poses,) * game.num_robots
    joint = (game.num_actions,) * game.num_robots
    rewards = np.zeros(len(states))
    batches = []
    for start in range(0, len(states), BATCH_ROWS):
        batch = states[start : start + BATCH_ROWS]
        poses, actions = decode_index(batch, counts), decode_index(policy[batch], joint)
        columns = list(game._transitions(poses, actions))
        rewards[start : start + len(batch)] = sum(prob * reward for prob, _, reward in columns)
        batches.append(([c[1] for c in columns], [c[0] for c in columns]))
    width = max(len(nexts) for nexts, _ in batches)
    succ = np.concatenate([_padded(nexts, width, 0) for nexts, _ in batches])
    prob_table = np.concatenate([_padded(probs, width, 0.0) for _, probs in batches])
    del batches
    if subset:
        position = np.full(game.num_states, -1, dtype=np.int64)
        position[states] = np.arange(len(states))
        succ = position[succ]
        leaks = (succ < 0) & (prob_table > 0)
        if leaks.any():
            s = int(states[np.flatnonzero(leaks.any(axis=1))[0]])
            raise ValueError(f"states is not closed under the policy: state {s} leaves it")
        succ = np.maximum(succ, 0)
    terminal = game.terminal[states]

    def backup(values: np.ndarray) -> np.ndarray:
        new_values = rewards + game.gamma * np.einsum("ij,ij->i", prob_table, values[succ])
        new_values[terminal] = 0.0
        return new_values

    values = fixed_point(backup, len(states), game.gamma, tol, max_iter)
    if not subset:
        return values
    out = np.full(game.num_states, np.nan)
    out[states] = values
    return out
