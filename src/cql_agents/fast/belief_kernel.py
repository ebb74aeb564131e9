"""The belief-filter twin of the numba kernels: `BeliefStateWrapper`'s sensor and exact
Bayes filter (`topo_nav_env.wrappers`), operation for operation (see `cql_agents.fast.loop`)."""

from __future__ import annotations

import numpy as np
from numba import njit

from cql_agents.fast.arrays import (
    B_COUNT,
    B_ERROR,
    B_JOINT,
    B_LEN,
    B_MLS,
    B_POS,
    buffered_uniform,
)

# ---------------------------------------------------------------------- the belief wrapper
# `BeliefStateWrapper`'s sensor and exact filter (`topo_nav_env.wrappers.belief`), repeated
# operation for operation, on a `Belief`: its constant tables `tab` (`BeliefTables`, from the
# wrapper, `belief_tables.filter_tables`) and its state `bel` (`BeliefState`, from `get_sim_state()`).


@njit(cache=True, _nrt=False)
def _sensor_uniform(rng, buf, ibel, block):
    """The wrapper's next sensor uniform: its buffer refilled with ``rng.random(block)``."""
    return buffered_uniform(rng, buf, ibel, B_POS, B_LEN, block)


@njit(cache=True, _nrt=False)
def _sense(state, belief):
    """`BeliefStateWrapper._sense` of joint state `state` into the new readings (one uniform
    per robot in robot order, none without noise)."""
    tab, bel, noise = belief.tables, belief.state, belief.noise
    neighbours, neighbour_count = tab.neighbours, tab.neighbour_count
    pose_strides, pose_counts = tab.pose_strides, tab.pose_counts
    buf, ibel, readings = bel.buffer, bel.ints, bel.readings
    for k in range(pose_strides.shape[0]):
        pose = (state // pose_strides[k]) % pose_counts[k]
        if noise != 0.0:
            u = _sensor_uniform(belief.rng, buf, ibel, belief.block)
            if u < noise:
                n = neighbour_count[k, pose]
                if n > 0:
                    pose = neighbours[k, pose, min(int(u / noise * n), n - 1)]
        readings[1, k] = pose


@njit(cache=True, _nrt=False)
def _joint_likelihood(state, tab, readings):
    """``O(z | state)``: the robots' likelihoods multiplied in robot order (0 if any is 0)."""
    allowed, allowed_count, likelihood = tab.allowed, tab.allowed_count, tab.likelihood
    pose_strides, pose_counts = tab.pose_strides, tab.pose_counts
    lik = 0.0
    for k in range(pose_strides.shape[0]):
        pose = (state // pose_strides[k]) % pose_counts[k]
        r = readings[1, k]
        value = 0.0
        for i in range(allowed_count[k, r]):
            if allowed[k, r, i] == pose:
                value = likelihood[k, r, i]
                break
        lik = value if k == 0 else lik * value
    return lik


@njit(cache=True, _nrt=False)
def _normalise_joint(count, bel):
    """`_set_joint`'s end: drop zero weights of the (ascending) support, divide by the total
    added in order, the most likely state is the first largest weight."""
    ibel, jstates, jprobs = bel.ints, bel.states, bel.probs
    kept = 0
    for i in range(count):
        if jprobs[i] > 0:
            jstates[kept], jprobs[kept] = jstates[i], jprobs[i]
            kept += 1
    total = jprobs[0]
    for i in range(1, kept):
        total = total + jprobs[i]
    best = 0
    for i in range(kept):
        jprobs[i] = jprobs[i] / total
        if jprobs[i] > jprobs[best]:
            best = i
    ibel[B_JOINT], ibel[B_COUNT], ibel[B_MLS] = 1, kept, jstates[best]


@njit(cache=True, _nrt=False)
def _merge_joint(m, bel):
    """`_merge` + `_normalise_joint` of the m weighted entries in ``bel.entry_*``: each
    state's weights added in entry order (from its first), the states sorted ascending."""
    ibel, jstates, jprobs = bel.ints, bel.states, bel.probs
    pstates, pw, slot = bel.entry_states, bel.entry_weights, bel.slot
    nonzero = False
    for i in range(m):
        if pw[i] != 0.0:
            nonzero = True
            break
    if not nonzero:  # the wrapper's zero-likelihood restart: impossible with the true noise
        ibel[B_ERROR] = 1
        return
    count = 0
    for i in range(m):
        s = pstates[i]
        at = slot[s]
        if at < 0:
            slot[s] = count
            jstates[count], jprobs[count] = s, pw[i]
            count += 1
        else:
            jprobs[at] = jprobs[at] + pw[i]
    for i in range(count):
        slot[jstates[i]] = -1
    for i in range(1, count):  # insertion sort by state (distinct states)
        s, w = jstates[i], jprobs[i]
        j = i - 1
        while j >= 0 and jstates[j] > s:
            jstates[j + 1], jprobs[j + 1] = jstates[j], jprobs[j]
            j -= 1
        jstates[j + 1], jprobs[j + 1] = s, w
    _normalise_joint(count, bel)


@njit(cache=True, _nrt=False)
def _joint_step(joint, terminated, tab, bel):
    """`BeliefStateWrapper._joint_step`: predict the sparse belief through the model's rows,
    keep the positive weights agreeing with the termination flag, correct, merge."""
    terminal, next_states, next_probs = tab.terminal, tab.next_states, tab.next_probs
    ibel, readings = bel.ints, bel.readings
    jstates, jprobs = bel.states, bel.probs
    pstates, pw = bel.entry_states, bel.entry_weights
    m = 0
    for i in range(ibel[B_COUNT]):
        src, p = jstates[i], jprobs[i]
        for o in range(next_states.shape[2]):
            w = next_probs[src, joint, o] * p
            s2 = next_states[src, joint, o]
            if w > 0 and (terminal[s2] != 0) == terminated:
                pstates[m] = s2
                pw[m] = w * _joint_likelihood(s2, tab, readings)
                m += 1
    _merge_joint(m, bel)


@njit(cache=True, _nrt=False)
def _finish_factored(terminated, conditioned, tab, bel):
    """`BeliefStateWrapper._finish_factored` on the posterior in ``bel`` (vals, sums, readings
    [0]): the termination conditioning (joint support when it removes mass) and the MLS."""
    allowed, allowed_count = tab.allowed, tab.allowed_count
    near_terminal, terminal = tab.near_terminal, tab.terminal
    pose_strides = tab.pose_strides
    ibel, vals, sums, readings = bel.ints, bel.vals, bel.sums, bel.readings
    jstates, jprobs, digits = bel.states, bel.probs, bel.digits
    n, depth = vals.shape
    if conditioned:
        check = terminated
        if not check:
            check = True
            for k in range(n):
                if near_terminal[k, readings[0, k]] == 0:
                    check = False
                    break
        if check:  # `_factored_joint`: the product support, robot n-1 fastest
            count = 1
            for k in range(n):
                count *= allowed_count[k, readings[0, k]]
            go = terminated
            for f in range(count):
                rest = f
                for k in range(n - 1, -1, -1):
                    size = allowed_count[k, readings[0, k]]
                    digits[k] = rest % size
                    rest //= size
                state, prob = 0, 0.0
                for k in range(n):
                    i = digits[k]
                    state += allowed[k, readings[0, k], i] * pose_strides[k]
                    v = vals[k, i] / sums[k]
                    prob = v if k == 0 else prob * v
                jstates[f], jprobs[f] = state, prob
                if terminal[state] != 0 and prob != 0.0:
                    go = True
            if go:  # `_set_joint`: keep the states agreeing with the flag (still ascending)
                kept, nonzero = 0, False
                for f in range(count):
                    if (terminal[jstates[f]] != 0) == terminated:
                        jstates[kept], jprobs[kept] = jstates[f], jprobs[f]
                        nonzero = nonzero or jprobs[kept] != 0.0
                        kept += 1
                if not nonzero:
                    ibel[B_ERROR] = 1
                    return
                _normalise_joint(kept, bel)
                return
    mls = 0
    for k in range(n):
        best = 0
        for i in range(1, depth):
            if vals[k, i] > vals[k, best]:
                best = i
        mls += allowed[k, readings[0, k], best] * pose_strides[k]
    ibel[B_JOINT], ibel[B_MLS] = 0, mls


@njit(cache=True, _nrt=False)
def _factored_step(joint, terminated, tab, bel):
    """`BeliefStateWrapper._factored_step`: each robot's block ``O(r1 | q) P(q | p, a)`` times
    its values, the products added in column order; rescaled when a total is below 1e-30."""
    blocks, block_ptr, block_row = tab.blocks, tab.block_ptr, tab.block_row
    block_reading, block_base = tab.block_reading, tab.block_base
    pose_counts = tab.pose_counts
    action_strides, action_counts = tab.action_strides, tab.action_counts
    ibel, vals, sums, readings = bel.ints, bel.vals, bel.sums, bel.readings
    post, rows = bel.post, bel.rows
    n, depth = vals.shape
    for k in range(n):
        a = (joint // action_strides[k]) % action_counts[k]
        at = block_base[k] + a * pose_counts[k] + readings[0, k]
        lo, hi = block_ptr[at], block_ptr[at + 1]
        r1 = readings[1, k]
        while lo < hi:  # bisect for r1 among the entries' new readings
            mid = (lo + hi) // 2
            if block_reading[mid] < r1:
                lo = mid + 1
            else:
                hi = mid
        if lo == block_ptr[at + 1] or block_reading[lo] != r1:
            ibel[B_ERROR] = 1  # a reading of zero likelihood: impossible with the true noise
            return
        rows[k] = block_row[lo]
    lowest = np.inf
    for k in range(n):
        row = rows[k]
        for i in range(depth + 1):
            acc = blocks[row, i, 0] * vals[k, 0]
            for j in range(1, depth):
                acc = acc + blocks[row, i, j] * vals[k, j]
            post[k, i] = acc
        if post[k, depth] == 0.0:
            ibel[B_ERROR] = 1
            return
        lowest = min(lowest, post[k, depth])
    for k in range(n):
        total = post[k, depth]
        for i in range(depth):
            vals[k, i] = post[k, i] / total if lowest < 1e-30 else post[k, i]
        sums[k] = 1.0 if lowest < 1e-30 else total
        readings[0, k] = readings[1, k]
    _finish_factored(terminated, True, tab, bel)


@njit(cache=True, _nrt=False)
def belief_step(s2, joint, terminated, belief):
    """`BeliefStateWrapper.step`'s sensing and filtering after the base env reached `s2`."""
    tab, bel = belief.tables, belief.state
    _sense(s2, belief)
    if bel.ints[B_JOINT] == 0:
        _factored_step(joint, terminated, tab, bel)
    else:
        readings = bel.readings
        for k in range(readings.shape[1]):
            readings[0, k] = readings[1, k]
        _joint_step(joint, terminated, tab, bel)


@njit(cache=True, _nrt=False)
def belief_reset(s, belief):
    """`BeliefStateWrapper.reset` (no seed, no options) after the base env reset to `s`."""
    tab, bel = belief.tables, belief.state
    allowed, allowed_count = tab.allowed, tab.allowed_count
    likelihood, marginals = tab.likelihood, tab.marginals
    _sense(s, belief)
    ibel, vals, sums, readings = bel.ints, bel.vals, bel.sums, bel.readings
    n, depth = vals.shape
    for k in range(n):
        readings[0, k] = readings[1, k]
    if belief.factored:
        for k in range(n):
            r = readings[0, k]
            for i in range(depth):
                vals[k, i] = 0.0
            for i in range(allowed_count[k, r]):
                vals[k, i] = likelihood[k, r, i] * marginals[k, allowed[k, r, i]]
            total = vals[k, 0]
            for i in range(1, depth):
                total = total + vals[k, i]
            if total == 0.0:
                ibel[B_ERROR] = 1
                return
            sums[k] = total
        _finish_factored(False, False, tab, bel)
    else:  # `_joint_correct` of the initial distribution
        initial_states, initial_probs = tab.initial_states, tab.initial_probs
        pstates, pw = bel.entry_states, bel.entry_weights
        m = 0
        for i in range(initial_states.shape[0]):
            if initial_probs[i] > 0:
                pstates[m] = initial_states[i]
                pw[m] = initial_probs[i] * _joint_likelihood(initial_states[i], tab, readings)
                m += 1
        _merge_joint(m, bel)
