"""The belief wrapper's exact Bayes filters over joint states (see `wrappers.belief`).

`BeliefFilter` is the one interface: `reset` with the first reading, `step` with the robots'
actions, the new reading and the termination flag, the belief (`support`, `belief`,
``most_likely``) and its state as plain values (`get_state`/`set_state`). Two filters implement
it: `JointFilter` (a sparse belief over joint states) and `FactoredFilter` (one belief per robot,
exact while the robots move and read independently). A factored `step` that loses the product
form returns the `JointFilter` it handed the belief to; the caller replaces its filter by the
one returned.

Every sum has a fixed order (`np.add.accumulate`, `_merge`): the compiled backend
(`cql_agents.fast`) repeats the same additions.
"""

from __future__ import annotations

import weakref
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from numpy.typing import DTypeLike

from topo_nav_env.wrappers.sensor import likelihood

_FACTORABLE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_TABLES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()

Reading = tuple[int, ...]


def factorable(model) -> bool:
    """True when the model's non-terminal rows are the Kronecker product of its `motions` and its
    initial distribution is a product (checked once per model, with random test vectors)."""
    cached = _FACTORABLE.get(model)
    if cached is not None:
        return cached
    ok = model.motions is not None and len(model.motions) == model.num_robots
    if ok:
        ok = all(
            m.num_poses == p and m.num_actions == a
            for m, p, a in zip(model.motions, model.pose_counts, model.action_counts, strict=True)
        )
    if ok:
        live = ~np.asarray(model.terminal, dtype=bool)
        rng = np.random.default_rng(0)
        matrices = [m.matrix() for m in model.motions]  # (p, a, p')
        n = model.num_robots
        order = [2 * k for k in range(n)] + [2 * k + 1 for k in range(n)]
        for _ in range(2):
            v = rng.random(model.num_states)
            sparse = (model.next_probs * v[model.next_states]).sum(axis=-1)
            x = v.reshape(model.pose_counts)
            for mat in matrices:  # contract robot k's next pose; (s_k, a_k) go last
                x = np.tensordot(x, mat, axes=([0], [2]))
            factored = x.transpose(order).reshape(sparse.shape)
            if not np.allclose(sparse[live], factored[live], rtol=1e-9, atol=1e-12):
                ok = False
                break
    if ok:
        ok = _product_factors(model.initial, model.pose_counts) is not None
    _FACTORABLE[model] = ok
    return ok


def _product_factors(joint: np.ndarray, counts: tuple[int, ...]) -> list[np.ndarray] | None:
    """Per-robot marginals of `joint` if it is their outer product, else None."""
    tensor = np.asarray(joint, dtype=float).reshape(counts)
    n = len(counts)
    marginals = [tensor.sum(axis=tuple(j for j in range(n) if j != k)) for k in range(n)]
    product = marginals[0]
    for m in marginals[1:]:
        product = np.multiply.outer(product, m)
    if not np.allclose(product, tensor, rtol=0, atol=1e-12):
        return None
    return marginals


def _row_sums(values: np.ndarray) -> list[float]:
    """Each row's total, added left to right (`np.add.accumulate` is sequential by definition,
    `sum` is pairwise): the compiled backend repeats the same additions."""
    return np.add.accumulate(values, axis=1)[:, -1].tolist()


def _merge(states: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The distinct `states` ascending, each with the sum of its `weights` added in input order
    (what ``np.unique`` + ``np.bincount`` compute, with the order of the additions fixed: a
    stable sort keeps each state's weights in input order, and `np.add.accumulate` along the
    rows of a zero-padded table adds them left to right; the padding adds +0.0)."""
    if states.size < 2:
        return states, weights
    order = np.argsort(states, kind="stable")
    states, weights = states[order], weights[order]
    first = np.empty(states.size, dtype=bool)
    first[0] = True
    np.not_equal(states[1:], states[:-1], out=first[1:])
    if first.all():
        return states, weights
    starts = np.flatnonzero(first)
    group = np.cumsum(first) - 1
    column = np.arange(states.size) - starts[group]
    table = np.zeros((starts.size, int(column.max()) + 1))
    table[group, column] = weights
    return states[starts], np.add.accumulate(table, axis=1)[:, -1]


class BeliefFilter(ABC):
    """An exact Bayes filter over the joint states of `model` (its index order, robot 0 most
    significant), conditioned on joint readings and the termination flag.

    Args:
        model: the env's exact `TeamModel` (``next_states``, ``next_probs``, ``pose_counts``,
            ``action_counts``, ``initial``, ``terminal``).
        on_zero: called with the reading when it has zero likelihood under the belief, before
            the belief restarts from the reading alone.
    """

    def __init__(self, model, on_zero: Callable[[Reading], None]) -> None:
        self.model = model
        self.on_zero = on_zero
        self.counts = tuple(int(c) for c in model.pose_counts)
        self.n = len(self.counts)
        self.num_states = int(np.prod(self.counts))
        self.strides = [int(np.prod(self.counts[k + 1 :])) for k in range(self.n)]
        self.terminal = np.asarray(model.terminal, dtype=bool)
        self.reading: Reading = ()  # the last joint reading (per-robot poses)
        self.most_likely = -1  # joint index of the mode (ties: lowest); -1 before `reset`

    @abstractmethod
    def reset(self, reading: Reading, start: int | None) -> None:
        """The first correction, of the model's initial distribution (a point mass at joint state
        `start` when given) by `reading`."""

    @abstractmethod
    def step(self, actions: Sequence[int], reading: Reading, terminated: bool) -> BeliefFilter:
        """Predict through the robots' `actions` (in robot order), correct by `reading` and the
        termination flag; returns the filter that holds the posterior (self, or the filter it
        handed the belief to)."""

    @abstractmethod
    def support(self) -> tuple[np.ndarray, np.ndarray]:
        """The belief's support as ascending joint states and their probabilities."""

    @abstractmethod
    def get_state(self) -> dict[str, Any]:
        """``readings``, ``vals``, ``sums``, ``joint`` and ``mls`` of
        `BeliefStateWrapper.get_sim_state` (copies)."""

    @abstractmethod
    def set_state(self, state: dict[str, Any]) -> None:
        """Continue from a `get_state` value of a filter of this kind."""

    def belief(self, dtype: DTypeLike = np.float64) -> np.ndarray:
        """The dense joint belief vector (a new array)."""
        out = np.zeros(self.num_states, dtype=dtype)
        states, probs = self.support()
        out[states] = probs
        return out


class JointFilter(BeliefFilter):
    """The belief as (joint states, probabilities) on its support, predicted through the model's
    sparse rows ``next_states`` / ``next_probs``; exact for any model.

    Args:
        model, on_zero: as `BeliefFilter`.
        likelihoods: per robot, the sensor model's ``O[q, r]`` (`sensor.likelihood`).
    """

    def __init__(
        self, model, on_zero: Callable[[Reading], None], likelihoods: list[np.ndarray]
    ) -> None:
        super().__init__(model, on_zero)
        self.likelihoods = likelihoods
        action_counts = tuple(int(a) for a in model.action_counts)
        self.action_strides = [int(np.prod(action_counts[k + 1 :])) for k in range(self.n)]
        self._joint: tuple[np.ndarray, np.ndarray] | None = None

    def reset(self, reading: Reading, start: int | None) -> None:
        if start is not None:
            src, prior = np.array([start]), np.ones(1)
        else:
            src = np.flatnonzero(self.model.initial)
            prior = np.asarray(self.model.initial, dtype=float)[src]
        self._correct(src, prior, reading, None)

    def step(self, actions: Sequence[int], reading: Reading, terminated: bool) -> JointFilter:
        if self._joint is None:
            raise RuntimeError("no joint belief yet: call reset() first")
        joint_action = 0
        for action, stride in zip(actions, self.action_strides, strict=True):
            joint_action += int(action) * stride
        src, probs = self._joint
        succ = self.model.next_states[src, joint_action].ravel()
        w = (self.model.next_probs[src, joint_action] * probs[:, None]).ravel()
        self._correct(succ, w, reading, terminated)
        return self

    def handover(self, states, w, reading: Reading, terminated: bool | None) -> JointFilter:
        """Take over the belief with weights `w` of `states` (in any order, repeats allowed),
        conditioned on the termination flag when given; returns self."""
        self._set(states, w, reading, terminated)
        return self

    def support(self) -> tuple[np.ndarray, np.ndarray]:
        if self._joint is None:
            raise RuntimeError("no joint belief yet: call reset() first")
        return self._joint

    def get_state(self) -> dict[str, Any]:
        states, probs = self.support()
        return {
            "readings": tuple(self.reading),
            "vals": None,
            "sums": None,
            "joint": (states.copy(), probs.copy()),
            "mls": int(self.most_likely),
        }

    def set_state(self, state: dict[str, Any]) -> None:
        states, probs = state["joint"]
        self._joint = (np.array(states, dtype=np.intp), np.array(probs, dtype=float))
        self.reading = tuple(int(r) for r in state["readings"])
        self.most_likely = int(state["mls"])

    def _likelihood(self, states: np.ndarray, reading: Reading) -> np.ndarray:
        poses = np.unravel_index(states, self.counts)
        lik = self.likelihoods[0][poses[0], reading[0]]
        for k in range(1, self.n):
            lik = lik * self.likelihoods[k][poses[k], reading[k]]
        return lik

    def _correct(self, states, w, reading: Reading, terminated: bool | None) -> None:
        keep = w > 0
        if terminated is not None:
            keep &= self.terminal[states] == terminated
        states, w = states[keep], w[keep]
        w = w * self._likelihood(states, reading)
        if w.size == 0 or not w.any():
            self.on_zero(reading)
            states, w = self._restart(reading, terminated)
        self._set(states, w, reading, None)

    def _set(self, states, w, reading: Reading, terminated: bool | None) -> None:
        """The belief from weights `w` of `states` (in any order, repeats allowed): keep the
        states agreeing with the termination flag (when given), add up repeated states
        (`_merge`), drop zeros and normalise by the sequential total."""
        if terminated is not None:
            keep = self.terminal[states] == terminated
            states, w = states[keep], w[keep]
            if not w.any():
                self.on_zero(reading)
                states, w = self._restart(reading, terminated)
        states, w = _merge(states, w)
        keep = w > 0
        states, w = states[keep], w[keep]
        w = w / np.add.accumulate(w)[-1]
        self._joint = (states, w)
        self.reading = reading
        self.most_likely = int(states[int(np.argmax(w))])

    def _restart(self, reading: Reading, terminated: bool | None) -> tuple[np.ndarray, np.ndarray]:
        """The belief from the reading alone: uniform prior times the likelihood, conditioned on
        the termination flag; uniform over the flag's states if that is empty."""
        states = np.zeros(1, dtype=np.intp)
        for k, r in enumerate(reading):
            allowed = np.flatnonzero(self.likelihoods[k][:, r])
            states = (states[:, None] * self.counts[k] + allowed[None, :]).ravel()
        if terminated is not None:
            states = states[self.terminal[states] == terminated]
        if states.size:
            return states, self._likelihood(states, reading)
        states = np.flatnonzero(self.terminal == bool(terminated))
        return states, np.ones(states.size)


class _RobotTables:
    """One robot's precomputed prediction x correction blocks for the factored filter.

    A reading ``r`` allows the poses ``allowed[r]`` (ascending; those with ``O(r | q) > 0``, at most
    ``depth`` of them), so a robot's posterior always lives on the allowed poses of its last
    reading, as a vector of ``depth`` values (zero padded). For action ``a``, previous reading
    ``r0`` and new reading ``r1``, ``blocks[index[a][r0][r1]]`` is the (depth + 1, depth) matrix
    ``O(r1 | q) P(q | p, a)`` from ``allowed[r0]`` to ``allowed[r1]``, plus a last row of column
    sums, so one product gives the unnormalised posterior and its total. A reading missing from
    ``index[a][r0]`` has zero likelihood. ``like[r]`` is ``O(r | q)`` on ``allowed[r]`` (padded).
    """

    def __init__(self, world_map, motion, noise: float) -> None:
        lik = likelihood(world_map, motion, noise)
        num = motion.num_poses
        allowed = [np.flatnonzero(lik[:, r]) for r in range(num)]
        self.depth = D = max(len(a) for a in allowed)
        self.lik, self.allowed = lik, allowed
        self.allowed_list = [a.tolist() for a in allowed]
        self.like = np.zeros((num, D))
        for r, a in enumerate(allowed):
            self.like[r, : len(a)] = lik[a, r]
        padded = np.zeros((num, D), dtype=np.intp)
        valid = np.zeros((num, D), dtype=bool)
        for r, a in enumerate(allowed):
            padded[r, : len(a)] = a
            valid[r, : len(a)] = True
        possible = (lik > 0).astype(float)  # [q, r]: r can be read at q
        matrix = motion.matrix()  # (p, a, p')
        blocks: list[np.ndarray] = []
        self.index: list[list[dict[int, int]]] = []
        total = 0
        for action in range(motion.num_actions):
            move = matrix[:, action, :]
            # (r0, r1) pairs with a nonzero block: r1 readable at a pose reachable from allowed[r0]
            reach = (possible.T @ (move > 0)) > 0  # [r0, q]
            r0s, r1s = np.nonzero(reach.astype(float) @ possible > 0)
            before, after = padded[r0s], padded[r1s]  # (pairs, D)
            step = self.like[r1s][:, :, None] * move[before[:, None, :], after[:, :, None]]
            step *= valid[r0s][:, None, :]
            block = np.zeros((len(r0s), D + 1, D))
            block[:, :D] = step
            block[:, D] = step.sum(axis=1)
            blocks.append(block)
            per_action: list[dict[int, int]] = [{} for _ in range(num)]
            for row, (r0, r1) in enumerate(zip(r0s.tolist(), r1s.tolist(), strict=True)):
                per_action[r0][r1] = total + row
            total += len(r0s)
            self.index.append(per_action)
        self.blocks = np.concatenate(blocks)


def _robot_tables(world_map, motion, noise: float) -> _RobotTables:
    per_motion = _TABLES.setdefault(motion, {})
    key = (noise, world_map.key())
    tables = per_motion.get(key)
    if tables is None:
        tables = per_motion[key] = _RobotTables(world_map, motion, noise)
    return tables


class FactoredFilter(BeliefFilter):
    """One belief per robot over its poses, predicted with its own motion for its own action and
    corrected by its own likelihood; the joint belief is their outer product. Exact for a model
    that `factorable` accepts while the termination conditioning removes nothing: when it does
    (or at the final step) `step` hands the belief to `fallback` and returns it.

    A step is one precomputed block per robot (see `_RobotTables`): O(N · degree²), whatever the
    number of joint states. The values are kept unnormalised (``sums`` is each robot's total)
    and rescaled only when a total falls below 1e-30.

    Args:
        model, on_zero: as `BeliefFilter` (`factorable(model)` must hold).
        world_map: the env's `TopologicalMap`.
        motions: per robot, its motion model.
        noise: the sensor noise the filter assumes.
        fallback: the `JointFilter` (of the same model and likelihoods) that takes over when the
            product form breaks.

    Its constant tables, public for a compiled copy of `step` (`cql_agents.fast`):
    ``blocks[i]`` (``depth + 1`` rows of ``depth``: a robot's prediction-correction block, its
    last row the block's totals), ``block_index[k][a][r0]`` (robot k, action a, previous
    reading r0: the new readings and their block rows, ``{r1: i}``), ``near_terminal[k][r]``
    (whether reading r allows a pose of a terminal joint state) and ``marginals[k]`` (the
    factored prior).
    """

    def __init__(
        self,
        model,
        on_zero: Callable[[Reading], None],
        world_map,
        motions: Sequence,
        noise: float,
        fallback: JointFilter,
    ) -> None:
        super().__init__(model, on_zero)
        marginals = _product_factors(model.initial, self.counts)
        if marginals is None:
            raise ValueError("the env's initial distribution is not a product of per-robot ones")
        self.marginals = marginals
        self.fallback = fallback
        robots = [_robot_tables(world_map, m, noise) for m in motions]
        depth = max(t.depth for t in robots)
        if len({id(t) for t in robots}) == 1:
            blocks, offsets = robots[0].blocks, [0] * self.n
        else:  # different motions: pad every robot's blocks to one depth and stack them
            padded, offsets, total = [], [], 0
            for t in robots:
                b = np.zeros((len(t.blocks), depth + 1, depth))
                b[:, : t.depth, : t.depth] = t.blocks[:, : t.depth]
                b[:, depth, : t.depth] = t.blocks[:, t.depth]
                padded.append(b)
                offsets.append(total)
                total += len(t.blocks)
            blocks = np.concatenate(padded)
        self._robots, self.blocks, self.depth = robots, blocks, depth
        self._allowed_lists = [t.allowed_list for t in robots]
        self.block_index = [
            t.index
            if off == 0
            else [[{r: i + off for r, i in d.items()} for d in per] for per in t.index]
            for t, off in zip(robots, offsets, strict=True)
        ]
        terminal_poses = np.stack(
            np.unravel_index(np.flatnonzero(self.terminal), self.counts), axis=-1
        ).reshape(-1, self.n)
        self.near_terminal = []
        for k, t in enumerate(robots):
            mine = np.zeros(self.counts[k], dtype=bool)
            mine[terminal_poses[:, k]] = True
            self.near_terminal.append([bool(mine[a].any()) for a in t.allowed])
        self._vals, self._sums = np.zeros((self.n, depth)), [1.0] * self.n

    def reset(self, reading: Reading, start: int | None) -> None:
        if start is None:
            priors = self.marginals
        else:
            priors = []
            for k, pose in enumerate(np.unravel_index(start, self.counts)):
                prior = np.zeros(self.counts[k])
                prior[pose] = 1.0
                priors.append(prior)
        vals = np.zeros((self.n, self.depth))
        for k, (t, r) in enumerate(zip(self._robots, reading, strict=True)):
            allowed = t.allowed[r]
            vals[k, : len(allowed)] = t.lik[allowed, r] * priors[k][allowed]
        sums = _row_sums(vals)
        if 0.0 in sums:
            self.on_zero(reading)
            vals, sums = self._restart(reading)
        self._finish(vals, sums, reading, None)

    def step(self, actions: Sequence[int], reading: Reading, terminated: bool) -> BeliefFilter:
        """Predict + correct every robot's belief with its own block (see `_RobotTables`).

        ``post[k, i] = sum_j block_k[i, j] * vals[k, j]``, the products added in the order
        ``j = 0, 1, ...`` (`np.add.accumulate` is a sequential sum by definition; a matrix product
        would leave the order to BLAS), so that the compiled backend can repeat it bit for bit."""
        rows = []
        for index, action, r0, r1 in zip(
            self.block_index, actions, self.reading, reading, strict=True
        ):
            row = index[action][r0].get(r1)
            if row is None:
                break
            rows.append(row)
        else:
            products = self.blocks.take(rows, axis=0) * self._vals[:, None, :]  # (N, D + 1, D)
            post = np.add.accumulate(products, axis=2)[:, :, -1]  # (N, D + 1)
            depth = self.depth
            sums = post[:, depth].tolist()
            if 0.0 not in sums:
                if min(sums) < 1e-30:
                    post = post / post[:, depth:]
                    sums = [1.0] * self.n
                return self._finish(post[:, :depth], sums, reading, terminated)
        self.on_zero(reading)
        vals, sums = self._restart(reading)
        return self._finish(vals, sums, reading, terminated)

    def support(self) -> tuple[np.ndarray, np.ndarray]:
        """The product's support as sorted joint indices and their probabilities (each a product
        of the robots' normalised values, multiplied in robot order)."""
        factors = []
        for k, (table, r) in enumerate(zip(self._robots, self.reading, strict=True)):
            poses = table.allowed[r]
            factors.append((poses, self._vals[k, : len(poses)] / self._sums[k]))
        states, probs = factors[0]
        for k, (poses, v) in enumerate(factors[1:], start=1):
            states = (states[:, None] * self.counts[k] + poses[None, :]).ravel()
            probs = (probs[:, None] * v[None, :]).ravel()
        return states, probs

    def get_state(self) -> dict[str, Any]:
        return {
            "readings": tuple(self.reading),
            "vals": np.array(self._vals, dtype=float),
            "sums": list(self._sums),
            "joint": None,
            "mls": int(self.most_likely),
        }

    def set_state(self, state: dict[str, Any]) -> None:
        vals = np.array(state["vals"], dtype=float)
        if vals.shape != (self.n, self.depth):
            raise ValueError(f"vals has shape {vals.shape}, expected {(self.n, self.depth)}")
        self._vals, self._sums = vals, [float(x) for x in state["sums"]]
        self.reading = tuple(int(r) for r in state["readings"])
        self.most_likely = int(state["mls"])

    def _restart(self, reading: Reading) -> tuple[np.ndarray, list[float]]:
        vals = np.zeros((self.n, self.depth))
        for k, (t, r) in enumerate(zip(self._robots, reading, strict=True)):
            vals[k, : t.depth] = t.like[r]
        return vals, _row_sums(vals)

    def _finish(self, vals, sums, reading: Reading, terminated: bool | None) -> BeliefFilter:
        """Store the posterior (``vals``: (N, depth), unnormalised, totals ``sums``), apply the
        termination conditioning (handing over to the joint filter when it removes mass) and
        update the most likely state."""
        self._vals, self._sums, self.reading = vals, sums, reading
        if terminated is not None:
            check = terminated
            if not check:  # could the whole team be at its goals? (a cheap per-reading test)
                for near, r in zip(self.near_terminal, reading, strict=True):
                    if not near[r]:
                        break
                else:
                    check = True
            if check:
                states, probs = self.support()
                if terminated or probs[self.terminal[states]].any():
                    # the termination conditioning breaks the product form: go joint
                    return self.fallback.handover(states, probs, reading, terminated)
        mls = 0
        for allowed, r, best, stride in zip(
            self._allowed_lists, reading, vals.argmax(axis=1).tolist(), self.strides, strict=True
        ):
            mls += allowed[r][best] * stride
        self.most_likely = mls
        return self
