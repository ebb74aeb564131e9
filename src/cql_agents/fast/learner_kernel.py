"""The learners' twin of the numba kernels: `cql_agents.learners` and `cql_agents.bap`
(decisions with biased adaptive play, the Q-learning updates, replay) on the kernel's records,
draw for draw and float operation for float operation (see `cql_agents.fast.loop`)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from cql_agents.fast.arrays import (
    CENTRAL_Q,
    CQL,
    DISTRIBUTED_Q,
    HASH_MULTIPLIER,
    HYSTERETIC_Q,
    JOINT_ACTION_Q,
    S_EPSILON,
    S_EXPLORE,
    S_STEP,
    S_TEMPERATURE,
    SPECULATE_ALL,
    SPECULATE_LAST,
    prefetch,
    prefetch_record,
    python_sum,
    refill,
    take,
)
from cql_agents.replay import MASK as WEYL_MASK
from cql_agents.replay import WEYL


# ---------------------------------------------------------------------- sparse rows
@njit(cache=True, _nrt=False)
def _slot(keys, state):
    """The slot of joint state `state` in ``keys.slots``: its own, or the empty one where it
    goes (open addressing, linear probing; the table is never more than half full)."""
    slots, states = keys.slots, keys.states
    mask = slots.shape[0] - 1
    i = ((np.int64(state) * np.int64(HASH_MULTIPLIER)) >> 24) & mask
    while slots[i] != 0 and states[slots[i] - 1] != state:
        i = (i + 1) & mask
    return i


@njit(cache=True, _nrt=False)
def row_of(state, keys):
    """The learners' row of joint state `state`: the state itself with dense tables, else its
    number, -1 when never seen (`predict`'s ``UNSEEN``)."""
    if not keys.on:
        return np.int64(state)
    return keys.slots[_slot(keys, state)] - 1


@njit(cache=True, _nrt=False)
def rehash(keys):
    """Fill ``keys.slots`` (zeroed) from the rows' states (after the tables grew)."""
    for row in range(keys.held[0]):
        keys.slots[_slot(keys, keys.states[row])] = row + 1


@njit(cache=True, _nrt=False, inline="always")
def numbered(state, hyper, learners, layout):
    """The row of joint state `state`, numbered when first seen (`EnvAdapter.keys`, then
    `TabularTeam._grow`): the new row initialised as `TabularLearner.ensure_states` does, for
    CQL with its global minimum count moved to 0. The caller leaves room for it (`run`)."""
    keys = learners.keys
    if not keys.on:
        return np.int64(state)
    i = _slot(keys, state)
    if keys.slots[i] != 0:
        return keys.slots[i] - 1
    row = keys.held[0]
    keys.held[0] = row + 1
    keys.slots[i] = row + 1
    keys.states[row] = state
    q, n_sa, n_s, gmin = learners.q, learners.n_sa, learners.n_s, learners.gmin
    for r in range(learners.distinct):
        width = layout.width[r]
        for a in range(width):
            q[row, r, a] = keys.q_init
            n_sa[row, r, a] = 0
        n_s[row, r] = 0
        if hyper.algo == CQL:
            learners.hist[row, r, 0] = 0
            learners.hist[row, r, 1] = 0
            if gmin[r, 0] > 0:
                gmin[r, 0], gmin[r, 1] = 0, 0
            gmin[r, 1] += width
        elif hyper.algo == DISTRIBUTED_Q:
            learners.policy[row, r] = -1
    return row


# ---------------------------------------------------------------------- the learners' decisions
@njit(cache=True, _nrt=False)
def _own_values(r, s, algo, q, layout, vals):
    """`TabularLearner.own_values` into vals[:num_own[r]]."""
    n, width, own = layout.num_own[r], layout.width[r], layout.own
    if algo == CQL or algo == JOINT_ACTION_Q:  # noqa: SIM109
        if width == n:
            for b in range(n):
                vals[b] = q[s, r, b]
        else:  # max over each own action's group, in joint order (finite values)
            for b in range(n):
                vals[b] = -np.inf
            for a in range(width):
                b = own[r, a]
                if q[s, r, a] > vals[b]:
                    vals[b] = q[s, r, a]
    else:
        for b in range(n):
            vals[b] = q[s, r, b]
    return n


@njit(cache=True, _nrt=False)
def _greedy(vals, n, r, buf, pos, best):
    """`TabularLearner._greedy` over all n actions."""
    top = vals[0]
    for b in range(1, n):
        if vals[b] > top:
            top = vals[b]
    count = 0
    for b in range(n):
        if vals[b] == top:
            best[count] = b
            count += 1
    if count == 1:
        return best[0]
    u = take(r, buf, pos)
    return -1 if u < 0.0 else best[int(u * count)]


@njit(cache=True, _nrt=False)
def _boltzmann(vals, n, tau, neumaier, r, buf, pos, weights):
    """`TabularLearner._boltzmann` over all n actions."""
    top = vals[0]
    for b in range(1, n):
        if vals[b] > top:
            top = vals[b]
    for b in range(n):
        if tau > 0:
            weights[b] = math.exp((vals[b] - top) / tau)
        else:
            weights[b] = 1.0 if vals[b] == top else 0.0
    u = take(r, buf, pos)
    if u < 0.0:
        return -1
    target = u * python_sum(weights, n, neumaier)
    for b in range(n):
        target -= weights[b]
        if target < 0:
            return b
    return n - 1


@njit(cache=True, _nrt=False)
def _greedy_row(q, r, s, n, buf, pos, best):
    """`JointActionQLearner._exploit`'s arg-max over the whole joint row (no mask)."""
    top = q[s, r, 0]
    for a in range(1, n):
        if q[s, r, a] > top:
            top = q[s, r, a]
    count = 0
    for a in range(n):
        if q[s, r, a] == top:
            best[count] = a
            count += 1
    if count == 1:
        return best[0]
    u = take(r, buf, pos)
    return -1 if u < 0.0 else best[int(u * count)]


@njit(cache=True, _nrt=False, inline="always")
def _biased_play(r, s, eps, respond, hyper, learners, layout, streams, scratch):
    """`cql_agents.bap.biased_play` on robot r's row and history of state s (``respond=False``:
    `predict`'s decision, the row's best joint action when the sample holds no eps-optimal
    one)."""
    q, hist, k, m = learners.q, learners.hist, hyper.k, hyper.m
    own, rest, stride = layout.own, layout.rest, layout.stride[r]
    n_own, width = layout.num_own[r], layout.width[r]
    buf, pos = streams.buf, streams.pos
    positions, sample, best = scratch.positions, scratch.sample, scratch.best
    top = q[s, r, 0]
    for a in range(1, width):
        if q[s, r, a] > top:
            top = q[s, r, a]
    threshold = top - eps
    length = np.int64(hist[s, r, 1])
    for i in range(length):
        positions[i] = i
    for i in range(k):
        u = take(r, buf, pos)
        if u < 0.0:
            return -1
        j = i + int(u * (length - i))
        positions[i], positions[j] = positions[j], positions[i]
    start = np.int64(hist[s, r, 0])
    for i in range(k):
        at = start + positions[i]
        sample[i] = np.int64(hist[s, r, 2 + (at - m if at >= m else at)])
    recent, recent_position = -1, -1
    for i in range(k):
        p, a = positions[i], sample[i]
        if q[s, r, a] >= threshold and p > recent_position:
            recent, recent_position = a, p
    if recent >= 0:
        others = rest[r, sample[0]]
        agree = True
        for i in range(k):
            if rest[r, sample[i]] != others:
                agree = False
                break
        if agree:
            return own[r, recent]
    if recent < 0 and not respond:  # `bap.greedy_joint`: the first best joint action's part
        top_a = 0
        for a in range(1, width):
            if q[s, r, a] > q[s, r, top_a]:
                top_a = a
        return own[r, top_a]
    # best response
    top_score, count = -1, 0
    for b in range(n_own):
        score = 0
        for i in range(k):
            if q[s, r, rest[r, sample[i]] + b * stride] >= threshold:
                score += 1
        if score > top_score:
            top_score, count = score, 0
        if score == top_score:
            best[count] = b
            count += 1
    if hyper.tie_value and count > 1:  # ties: the own actions of the row's best joint action
        top_value, kept = -math.inf, 0
        for i in range(count):
            value = -math.inf
            for a in range(width):
                if own[r, a] == best[i] and q[s, r, a] > value:
                    value = q[s, r, a]
            if value > top_value:
                top_value, kept = value, 0
            if value == top_value:
                best[kept] = best[i]
                kept += 1
        count = kept
    if count == 1:
        return best[0]
    u = take(r, buf, pos)
    return -1 if u < 0.0 else best[int(u * count)]


@njit(cache=True, _nrt=False, inline="always")
def _decide(r, s, explore, hyper, learners, layout, streams, scratch):
    """`TabularLearner.act(s, None, explore)`: (own action or -1 if out of draws, explored);
    `s` -1: a state the tables do not hold.

    ``explore=False`` is `predict`'s decision: no exploration draw, and CQL's states with too
    little history play greedily instead of exploring.
    """
    algo, sched = hyper.algo, hyper.schedules
    q, n_sa, policy, width = learners.q, learners.n_sa, learners.policy, layout.width
    buf, pos, vals, best = streams.buf, streams.pos, scratch.vals, scratch.best
    if s < 0:  # `TabularLearner.unseen_action` (predict only): uniform, one draw
        u = take(r, buf, pos)
        if u < 0.0:
            return -1, False
        return np.int64(u * layout.num_own[r]), False
    visits = learners.n_s[s, r]
    boltz = False
    if explore:
        u = take(r, buf, pos)
        if u < 0.0:
            return -1, False
        if visits < sched.shape[1]:
            boltz = u < sched[S_EXPLORE, visits]
        else:
            power, scale = hyper.explore_power, hyper.explore_scale
            boltz = u < hyper.explore_start * (1.0 + visits / scale) ** -power
    if not boltz:
        if algo == CQL:
            if learners.hist[s, r, 1] < hyper.k:
                if not explore:  # `CoordinatedQLearner._exploit` when predicting
                    n = _own_values(r, s, algo, q, layout, vals)
                    return _greedy(vals, n, r, buf, pos, best), False
                boltz = True
            else:
                if hyper.epsilon_global:
                    visits_min = learners.gmin[r, 0]
                else:
                    visits_min = n_sa[s, r, 0]
                    for a in range(1, width[r]):
                        if n_sa[s, r, a] < visits_min:
                            visits_min = n_sa[s, r, a]
                if visits_min < sched.shape[1]:
                    eps = sched[S_EPSILON, visits_min]
                else:
                    eps = hyper.epsilon_c * max(visits_min, 1) ** -hyper.epsilon_p
                action = _biased_play(r, s, eps, explore, hyper, learners, layout, streams, scratch)
                return action, False
        elif algo == JOINT_ACTION_Q:
            choice = _greedy_row(q, r, s, width[r], buf, pos, best)
            return (-1 if choice < 0 else layout.own[r, choice]), False
        elif algo == DISTRIBUTED_Q and policy[s, r] >= 0:
            return policy[s, r], False
        else:
            n = _own_values(r, s, algo, q, layout, vals)
            return _greedy(vals, n, r, buf, pos, best), False
    n = _own_values(r, s, algo, q, layout, vals)
    if visits < sched.shape[1]:
        tau = sched[S_TEMPERATURE, visits]
    else:
        power, scale = hyper.temperature_power, hyper.temperature_scale
        tau = hyper.temperature_start * (1.0 + visits / scale) ** -power
    return _boltzmann(vals, n, tau, hyper.neumaier, r, buf, pos, scratch.weights), True


@njit(cache=True, _nrt=False, inline="always")
def decide_team(s, key, explore, speculate, hyper, env, learners, layout, streams, scratch):
    """Every robot's `_decide` at learner state `key` (env state `s`), refilling a robot's
    stream when it runs dry, into ``scratch.actions`` and ``learners.explored``: the joint
    action. `speculate` (SPECULATE_*): which likely next states' records to request early."""
    q, actions, strides = learners.q, scratch.actions, layout.team_strides
    head_next, num_joint = env.tables.head.next_state, env.num_joint
    num_robots = q.shape[1]
    if speculate == SPECULATE_ALL:  # the likely next state of every joint action
        for j in range(num_joint):
            prefetch_record(q, head_next[s * num_joint + j])
    for r in range(num_robots):
        saved = streams.pos[r, 0]
        while True:
            action, explored = _decide(r, key, explore, hyper, learners, layout, streams, scratch)
            if action >= 0:
                break
            saved = refill(r, streams, saved)
        actions[r] = action
        learners.explored[r] = explored
        if speculate == SPECULATE_LAST and r == num_robots - 2:
            # all but the last robot have chosen: the likely next state of each joint action
            # still possible, requested while the last robot decides
            partial = s * num_joint
            for x in range(r + 1):
                partial += actions[x] * strides[x]
            for b in range(layout.num_own[r + 1]):
                prefetch_record(q, head_next[partial + b * strides[r + 1]])
    if hyper.algo == CENTRAL_Q:
        return actions[0]
    joint = 0
    for r in range(num_robots):
        joint += actions[r] * strides[r]
    return joint


# ---------------------------------------------------------------------- the learners' updates
@njit(cache=True, _nrt=False)
def _joint_table(algo):
    """The learner's table has a column per joint action (`TabularLearner.column`)."""
    return algo == CQL or algo == JOINT_ACTION_Q or algo == CENTRAL_Q  # noqa: SIM109


@njit(cache=True, _nrt=False, inline="always")
def _learn(hyper, q, n_sa, r, s, c, reward, s2, terminated, width):
    """`TabularLearner._learn`: eq. 5 on column c at the step size of its current count
    (`HystereticQLearner._rate`: `beta` when the update is negative)."""
    if terminated:
        target = reward
    else:
        best = q[s2, r, 0]
        for a in range(1, width):
            if q[s2, r, a] > best:
                best = q[s2, r, a]
        target = reward + hyper.gamma * best
    delta = target - q[s, r, c]
    sched = hyper.schedules
    if hyper.algo == HYSTERETIC_Q and not delta >= 0:
        rate = hyper.beta
    elif hyper.constant_step:
        rate = hyper.alpha
    elif n_sa[s, r, c] < sched.shape[1]:
        rate = sched[S_STEP, n_sa[s, r, c]]
    else:
        rate = n_sa[s, r, c] ** -hyper.omega
    q[s, r, c] += rate * delta


@njit(cache=True, _nrt=False, inline="always")
def _weyl_slot(d, size):
    """`ReplayBuffer.slots`: the slot of replay number `d` in a ring holding `size` (uint64)
    entries."""
    h = (np.uint64(d & WEYL_MASK) * np.uint64(WEYL)) & np.uint64(WEYL_MASK)
    return np.int64((h * size) >> np.uint64(32))


@njit(cache=True, _nrt=False, inline="always")
def _replay(r, s, joint, reward, s2, terminated, hyper, learners, layout):
    """`TabularLearner._replay` (`cql_agents.replay`): keep the transition in robot r's ring,
    then eq. 5 on the next `replay` slots of the Weyl sequence."""
    q, n_sa, ring, counters = learners.q, learners.n_sa, learners.ring, learners.counters
    own, width, replay = layout.own, layout.width[r], hyper.replay
    joint_table = _joint_table(hyper.algo)
    b_s, b_joint, b_reward, b_s2, b_term = ring
    capacity = b_s.shape[1]
    added, draws = counters[r, 0], counters[r, 1]
    slot = added % capacity
    b_s[r, slot], b_joint[r, slot], b_reward[r, slot] = s, joint, reward
    b_s2[r, slot], b_term[r, slot] = s2, terminated
    counters[r, 0] = added + 1
    size = np.uint64(min(added + 1, capacity))
    for d in range(draws, draws + replay):
        i = _weyl_slot(d, size)
        x, a = np.int64(b_s[r, i]), np.int64(b_joint[r, i])
        c = a if joint_table else own[r, a]
        _learn(hyper, q, n_sa, r, x, c, b_reward[r, i], np.int64(b_s2[r, i]), b_term[r, i], width)
    counters[r, 1] = draws + replay
    # hints for the next two steps (the ring may hold one and two more by then): the records
    # of the next step's replayed states, and the ring entries of the step after
    size = np.uint64(min(added + 2, capacity))
    for d in range(draws + replay, draws + 2 * replay):
        i = _weyl_slot(d, size)
        prefetch_record(q, b_s[r, i])
        prefetch_record(q, b_s2[r, i])
    size = np.uint64(min(added + 3, capacity))
    for d in range(draws + 2 * replay, draws + 3 * replay):
        at = r * capacity + _weyl_slot(d, size)
        prefetch(b_s, at * b_s.itemsize)
        prefetch(b_s2, at * b_s2.itemsize)
        prefetch(b_joint, at * b_joint.itemsize)
        prefetch(b_reward, at * b_reward.itemsize)
        prefetch(b_term, at * b_term.itemsize)


@njit(cache=True, _nrt=False, inline="always")
def _global_min_observe(r, s, c, n_sa, gmin, width, held):
    """`CoordinatedQLearner.observe`'s global minimum count (``gmin[r] = [minimum, entries at
    it]``), before ``n_sa[s, r, c]`` grows: when its last entry leaves the minimum, rescan."""
    if n_sa[s, r, c] != gmin[r, 0]:
        return
    gmin[r, 1] -= 1
    if gmin[r, 1] == 0:
        n_sa[s, r, c] += 1
        low, count = n_sa[0, r, 0], 0
        for x in range(held):
            for a in range(width):
                v = n_sa[x, r, a]
                if v < low:
                    low, count = v, 1
                elif v == low:
                    count += 1
        n_sa[s, r, c] -= 1
        gmin[r, 0], gmin[r, 1] = low, count


@njit(cache=True, _nrt=False)
def _append_history(r, s, joint, hist, m):
    """`CoordinatedQLearner.observe`'s ``history[s].append(joint)`` on robot r's ring."""
    start, length = np.int64(hist[s, r, 0]), np.int64(hist[s, r, 1])
    if length < m:
        at = start + length
        hist[s, r, 2 + (at - m if at >= m else at)] = joint
        hist[s, r, 1] = length + 1
    else:
        hist[s, r, 2 + start] = joint
        hist[s, r, 0] = start + 1 if start + 1 < m else 0


@njit(cache=True, _nrt=False, inline="always")
def _distributed_observe(r, s, c, reward, s2, terminated, width, hyper, learners, streams, scratch):
    """`DistributedQLearner.observe`: the optimistic max update of column c, then a new greedy
    policy entry when the row's maximum grew (or none was set yet)."""
    q, policy, vals = learners.q, learners.policy, scratch.vals
    learners.n_sa[s, r, c] += 1
    learners.n_s[s, r] += 1
    before = q[s, r, 0]
    for a in range(1, width):
        if q[s, r, a] > before:
            before = q[s, r, a]
    if terminated:
        target = reward
    else:
        top = q[s2, r, 0]
        for a in range(1, width):
            if q[s2, r, a] > top:
                top = q[s2, r, a]
        target = reward + hyper.gamma * top
    if target > q[s, r, c]:
        q[s, r, c] = target
    after = q[s, r, 0]
    for a in range(1, width):
        if q[s, r, a] > after:
            after = q[s, r, a]
    if after > before or policy[s, r] < 0:
        for a in range(width):
            vals[a] = q[s, r, a]
        saved = streams.pos[r, 0]
        while True:
            choice = _greedy(vals, width, r, streams.buf, streams.pos, scratch.best)
            if choice >= 0:
                break
            saved = refill(r, streams, saved)
        policy[s, r] = choice


@njit(cache=True, _nrt=False, inline="always")
def observe(r, s, joint, reward, s2, terminated, hyper, learners, layout, streams, scratch):
    """`TabularLearner.observe` of robot r (and its subclasses'): the counts, eq. 5, CQL's
    global minimum and history, replay; DistributedQ's own update."""
    algo, width = hyper.algo, layout.width[r]
    c = joint if _joint_table(algo) else layout.own[r, joint]
    if algo == DISTRIBUTED_Q:  # no replay (`DistributedQConfig`)
        _distributed_observe(
            r, s, c, reward, s2, terminated, width, hyper, learners, streams, scratch
        )
        return
    q, n_sa = learners.q, learners.n_sa
    if algo == CQL and hyper.epsilon_global:
        keys = learners.keys
        held = keys.held[0] if keys.on else n_sa.shape[0]
        _global_min_observe(r, s, c, n_sa, learners.gmin, width, held)
    n_sa[s, r, c] += 1
    learners.n_s[s, r] += 1
    _learn(hyper, q, n_sa, r, s, c, reward, s2, terminated, width)
    if algo == CQL:
        _append_history(r, s, joint, learners.hist, hyper.m)
    if hyper.replay > 0:
        _replay(r, s, joint, reward, s2, terminated, hyper, learners, layout)
