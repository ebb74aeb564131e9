"""The env twin of the numba kernels: `TeamNavEnv.step` and `reset`'s draws and outcomes,
from the dense model's outcome records (`state.env_tables`) or, on games of more than
`topo_nav_env.core.MEMO_ROWS` rows, from the robots' own motion rows (`state.motion_tables`),
draw for draw and float operation for float operation (see `cql_agents.fast.loop`)."""

from __future__ import annotations

import numpy as np
from numba import njit

from cql_agents.fast.arrays import (
    E_LEN,
    E_POS,
    F_COLLISION,
    F_TERMINAL,
    W_ACTION,
    W_NEXT_NODE,
    W_NEXT_POSE,
    W_NODE,
    W_POSE,
    buffered_uniform,
)

# ---------------------------------------------------------------------- the env


@njit(cache=True, _nrt=False)
def env_uniform(rng, buf, ints, block):
    """`TeamNavEnv._uniform`: the env's next buffered draw."""
    return buffered_uniform(rng, buf, ints, E_POS, E_LEN, block)


@njit(cache=True, _nrt=False, inline="always")
def env_step(s, joint, env):
    """`TeamNavEnv.step`'s outcome of `joint` in `s`: (next state, flags, reward)."""
    if env.factored:
        return _motion_step(s, joint, env.motion, env.rng, env.buf, env.ints, env.block)
    head, rewards = env.tables.head, env.tables.rewards
    row = s * env.num_joint + joint
    u = env_uniform(env.rng, env.buf, env.ints, env.block)
    if u < head.cdf[row]:  # the first outcome (the likeliest on the topo_nav worlds)
        return np.int64(head.next_state[row]), head.flags[row], rewards[head.reward[row]]
    # bisect_right: the first outcome whose cdf exceeds u (the last kept one's is 1.0)
    outcomes = env.tables.outcomes
    o = 1
    while outcomes.cdf[row, o] <= u:
        o += 1
    return (
        np.int64(outcomes.next_state[row, o]),
        outcomes.flags[row, o],
        rewards[outcomes.reward[row, o]],
    )


@njit(cache=True, _nrt=False)
def _motion_step(s, joint, motion, rng, buf, ints, block):
    """`TeamNavEnv.step` from the robots' motion rows (its ``else:`` branch): each robot's
    outcome picked hierarchically from one draw (robot 0's from it, the draw rescaled within
    that outcome's interval for robot 1, ...), the joint row (`_exact_poses`) where the draw
    lies within the margin of an interval's end; then collisions, goal and reward."""
    scan, low, width = motion.scan, motion.low, motion.width
    next_pose, next_node, pose_node = motion.next_pose, motion.next_node, motion.pose_node
    pose_counts, strides, goals = motion.pose_counts, motion.strides, motion.goals
    work = motion.work
    n, num_actions = strides.shape[0], scan.shape[2]
    u = env_uniform(rng, buf, ints, block)
    v, scale, s2, rest, terminal = u, 1.0, np.int64(0), joint, True
    for k in range(n - 1, -1, -1):  # the joint action's digits, robot 0 the most significant
        work[W_ACTION, k] = rest % num_actions
        rest //= num_actions
    for k in range(n):
        p, a = (s // strides[k]) % pose_counts[k], work[W_ACTION, k]
        work[W_POSE, k], work[W_NODE, k] = p, pose_node[k, p]
        terminal = terminal and pose_node[k, p] == goals[k]
        o = 0
        while scan[k, p, a, o] <= v:
            o += 1
        v = (v - low[k, p, a, o]) / width[k, p, a, o]
        scale *= width[k, p, a, o]
        work[W_NEXT_POSE, k], work[W_NEXT_NODE, k] = next_pose[k, p, a, o], next_node[k, p, a, o]
        s2 += next_pose[k, p, a, o] * strides[k]
    if terminal:  # absorbing (only set_sim_state leaves the robots there): stay, reward 0
        return np.int64(s), np.uint8(F_TERMINAL), 0.0
    margin = motion.margin
    if scale * (v if v < 0.5 else 1.0 - v) < margin or u >= 1.0 - margin:
        s2 = _exact_poses(u, motion)
    collision = False
    for i in range(n):
        here_i, there_i = work[W_NODE, i], work[W_NEXT_NODE, i]
        for j in range(i + 1, n):
            here_j, there_j = work[W_NODE, j], work[W_NEXT_NODE, j]
            if there_i == there_j or (
                motion.swap and here_i == there_j and here_j == there_i and here_i != there_i
            ):
                collision = True
    goal = True
    for k in range(n):
        goal = goal and work[W_NEXT_NODE, k] == goals[k]
    code = (1 if collision else 0) + (2 if goal else 0)
    flags = (F_COLLISION if collision else 0) | (F_TERMINAL if goal else 0)
    return s2, np.uint8(flags), motion.code_rewards[code]


@njit(cache=True, _nrt=False)
def _exact_poses(u, motion):
    """`TeamDynamics.exact_poses`: the outcome that the joint row of the poses and actions in
    ``motion.work`` picks for `u`; its next poses and nodes written there, its joint state
    returned. The row is `TeamDynamics.joint_outcomes`'s, streamed: each outcome's probability the
    product robot by robot (robot 0 first), outcomes in product order (robot n-1's fastest),
    those of probability 0 left out, the running sum added outcome by outcome; the first
    outcome whose sum exceeds `u` or reaches `CDF_SNAP` (where the row is 1), else the last."""
    prob, count, strides, work = motion.prob, motion.num_outcomes, motion.strides, motion.work
    next_pose, next_node = motion.next_pose, motion.next_node
    n = strides.shape[0]
    size = 1
    for k in range(n):
        size *= count[k, work[W_POSE, k], work[W_ACTION, k]]
    total, chosen = 0.0, 0
    for f in range(size):
        p, rest = 1.0, f
        for k in range(n - 1, -1, -1):  # the outcome's digits into the next-pose row
            width = count[k, work[W_POSE, k], work[W_ACTION, k]]
            work[W_NEXT_POSE, k] = rest % width
            rest //= width
        for k in range(n):
            q = prob[k, work[W_POSE, k], work[W_ACTION, k], work[W_NEXT_POSE, k]]
            p = q if k == 0 else p * q
        if p == 0.0:  # a product underflowed: no outcome
            continue
        chosen = f
        total += p
        if total > u or total >= motion.snap:
            break
    rest, s2 = chosen, np.int64(0)
    for k in range(n - 1, -1, -1):
        p, a = work[W_POSE, k], work[W_ACTION, k]
        o = rest % count[k, p, a]
        rest //= count[k, p, a]
        work[W_NEXT_POSE, k], work[W_NEXT_NODE, k] = next_pose[k, p, a, o], next_node[k, p, a, o]
        s2 += next_pose[k, p, a, o] * strides[k]
    return s2
