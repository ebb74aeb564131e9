"""The numba kernel: the whole `TabularTeam.learn` loop on an exact-model topo_nav world.

`run` advances the env and every robot by up to `n_steps` learning steps and stops early at a
logging boundary when asked to (so a Python callback can run between chunks). It mirrors, draw
for draw and float operation for float operation, `TeamNavEnv.step`/`reset`, the learners of
`cql_agents.learners`, `cql_agents.bap` and the counters of `TabularTeam.learn`:

- every robot ``r`` reads only its own slice ``[r]`` of the stacked arrays (its table, counters,
  histories, stream buffer and Generator ``rngs[r]``); the env reads its own Generator and buffer;
- histories are ring buffers in one record per state (one cache line or two):
  ``hist[r, s] = [start, length, entries...]``, entry ``i`` (0 = oldest) at
  ``2 + (start + i) % m``;
- a stream buffer holds ``spos[r, 1]`` draws of which ``spos[r, 0]`` are read; it is refilled
  with the next `BLOCK` draws of the robot's Generator (``rng.random()`` one at a time, the same
  values as ``rng.random(BLOCK)``) exactly when the Python `UniformStream` would be;
- schedules at visit counts below ``sched.shape[1]`` are looked up in tables the schedule objects
  computed (see `state.schedule_tables`), larger counts use the same ``pow`` expression;
- every function is compiled with ``_nrt=False``: no reference counting in the loop (it was a
  third of the run time), so nothing here allocates; the caller passes the scratch arrays.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# algorithms (the learner classes of cql_agents.learners)
CQL, JOINT_ACTION_Q, CENTRAL_Q, INDEPENDENT_Q, DISTRIBUTED_Q, HYSTERETIC_Q = range(6)

# fparams
F_GAMMA, F_EXP_START, F_EXP_SCALE, F_EXP_POWER = 0, 1, 2, 3
F_TEMP_START, F_TEMP_SCALE, F_TEMP_POWER = 4, 5, 6
F_OMEGA, F_ALPHA, F_BETA, F_EPS_C, F_EPS_P = 7, 8, 9, 10, 11
NUM_FPARAMS = 12
# iparams
I_ALGO, I_K, I_M, I_EPS_GLOBAL, I_CONST_ALPHA, I_NEUMAIER, I_HAS_OPTIMAL = 0, 1, 2, 3, 4, 5, 6
I_MAX_CYCLES, I_STOP_AT_LOG, I_LOG_INTERVAL, I_JOINT = 7, 8, 9, 10
I_BLOCK, I_ENV_BLOCK = 11, 12
NUM_IPARAMS = 13
# env integer state
E_POS, E_LEN, E_STATE, E_CYCLES, E_COLLISION, E_RESET = 0, 1, 2, 3, 4, 5
# interval counters (acc) and row columns
A_STEPS, A_DECISIONS, A_COORDINATED, A_OPTIMAL, A_COLLISIONS, A_EPISODES = 0, 1, 2, 3, 4, 5
A_TOTAL_EPISODES, A_TIMESTEPS = 6, 7
NUM_ACC = 8
G_RETURNS, G_EPISODE_RETURN, G_CUMULATIVE = 0, 1, 2
NUM_FACC = 3
# rows of the schedule tables: value at visit count n, computed by Python (see state.py)
S_EXPLORE, S_TEMPERATURE, S_STEP, S_EPSILON = 0, 1, 2, 3


@njit(cache=True, _nrt=False)
def _take(r, sbuf, spos):
    """The next buffered draw of robot r's stream, or -1.0 when the buffer is used up.

    Helpers never touch a Generator: they return -1 when a draw is missing, and `run` refills
    the buffer exactly then, at the draw where `UniformStream` would, and repeats the decision
    from its start (decisions only read the tables, so the repeat reads the same draws).
    """
    i = spos[r, 0]
    if i == spos[r, 1]:
        return -1.0
    spos[r, 0] = i + 1
    return sbuf[r, i]


@njit(cache=True, _nrt=False)
def _bisect_right(a, x):
    lo, hi = 0, a.shape[0]
    while lo < hi:
        mid = (lo + hi) // 2
        if x < a[mid]:
            hi = mid
        else:
            lo = mid + 1
    return lo


@njit(cache=True, _nrt=False)
def _python_sum(values, n, neumaier):
    """Python's ``sum(list_of_floats)``: left to right (3.11), Neumaier-compensated (3.12+)."""
    total = 0.0 + values[0]
    if not neumaier:
        for i in range(1, n):
            total += values[i]
        return total
    c = 0.0
    for i in range(1, n):
        x = values[i]
        t = total + x
        if abs(total) >= abs(x):
            c += (total - t) + x
        else:
            c += (x - t) + total
        total = t
    if c != 0.0 and math.isfinite(c):
        total += c
    return total


@njit(cache=True, _nrt=False)
def _own_values(q, r, s, algo, own, num_own, width, vals):
    """`TabularLearner.own_values` into vals[:num_own[r]]."""
    n = num_own[r]
    if algo == CQL or algo == JOINT_ACTION_Q:  # noqa: SIM109
        if width[r] == n:
            for b in range(n):
                vals[b] = q[r, s, b]
        else:  # max over each own action's group, in joint order (finite values)
            for b in range(n):
                vals[b] = -np.inf
            for a in range(width[r]):
                b = own[r, a]
                if q[r, s, a] > vals[b]:
                    vals[b] = q[r, s, a]
    else:
        for b in range(n):
            vals[b] = q[r, s, b]
    return n


@njit(cache=True, _nrt=False)
def _greedy(vals, n, r, sbuf, spos, best):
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
    u = _take(r, sbuf, spos)
    return -1 if u < 0.0 else best[int(u * count)]


@njit(cache=True, _nrt=False)
def _boltzmann(vals, n, tau, neumaier, r, sbuf, spos, weights):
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
    u = _take(r, sbuf, spos)
    if u < 0.0:
        return -1
    target = u * _python_sum(weights, n, neumaier)
    for b in range(n):
        target -= weights[b]
        if target < 0:
            return b
    return n - 1


@njit(cache=True, _nrt=False)
def _biased_play(
    q, r, s, eps, hist, k, m, own, rest, stride, n_own, width,
    sbuf, spos, positions, sample, best,
):  # fmt: skip
    """`cql_agents.bap.biased_play` on robot r's row and history of state s."""
    top = q[r, s, 0]
    for a in range(1, width):
        if q[r, s, a] > top:
            top = q[r, s, a]
    threshold = top - eps
    length = hist[r, s, 1]
    for i in range(length):
        positions[i] = i
    for i in range(k):
        u = _take(r, sbuf, spos)
        if u < 0.0:
            return -1
        j = i + int(u * (length - i))
        positions[i], positions[j] = positions[j], positions[i]
    start = hist[r, s, 0]
    for i in range(k):
        at = start + positions[i]
        sample[i] = hist[r, s, 2 + (at - m if at >= m else at)]
    recent, recent_position = -1, -1
    for i in range(k):
        p, a = positions[i], sample[i]
        if q[r, s, a] >= threshold and p > recent_position:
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
    # best response
    top_score, count = -1, 0
    for b in range(n_own):
        score = 0
        for i in range(k):
            if q[r, s, rest[r, sample[i]] + b * stride] >= threshold:
                score += 1
        if score > top_score:
            top_score, count = score, 0
        if score == top_score:
            best[count] = b
            count += 1
    if count == 1:
        return best[0]
    u = _take(r, sbuf, spos)
    return -1 if u < 0.0 else best[int(u * count)]


@njit(cache=True, _nrt=False)
def _observe(
    q, n_sa, n_s, r, s, c, reward, s2, terminated, width, gamma, const_alpha, alpha, omega,
    hysteretic, beta, sched,
):  # fmt: skip
    """`TabularLearner.observe` (and the hysteretic rate) on column c."""
    n_sa[r, s, c] += 1
    n_s[r, s] += 1
    if terminated:
        target = reward
    else:
        best = q[r, s2, 0]
        for a in range(1, width):
            if q[r, s2, a] > best:
                best = q[r, s2, a]
        target = reward + gamma * best
    delta = target - q[r, s, c]
    if hysteretic and not delta >= 0:
        rate = beta
    elif const_alpha:
        rate = alpha
    elif n_sa[r, s, c] < sched.shape[1]:
        rate = sched[S_STEP, n_sa[r, s, c]]
    else:
        rate = n_sa[r, s, c] ** -omega
    q[r, s, c] += rate * delta


@njit(cache=True, _nrt=False)
def _greedy_row(q, r, s, n, sbuf, spos, best):
    """`JointActionQLearner._exploit`'s arg-max over the whole joint row (no mask)."""
    top = q[r, s, 0]
    for a in range(1, n):
        if q[r, s, a] > top:
            top = q[r, s, a]
    count = 0
    for a in range(n):
        if q[r, s, a] == top:
            best[count] = a
            count += 1
    if count == 1:
        return best[0]
    u = _take(r, sbuf, spos)
    return -1 if u < 0.0 else best[int(u * count)]


@njit(cache=True, _nrt=False)
def _decide(
    fparams, iparams, sched, r, s, q, n_sa, n_s, hist, policy, gmin, own, rest, stride,
    num_own, width, sbuf, spos, vals, weights, positions, sample, best,
):  # fmt: skip
    """`TabularLearner.act(s, None, explore=True)`: (own action or -1 if out of draws, explored).

    (At most 30 arguments: CPython passes longer calls as ``*args``, which numba cannot inline.)
    """
    algo, k, m = iparams[I_ALGO], iparams[I_K], iparams[I_M]
    eps_global, neumaier = iparams[I_EPS_GLOBAL] != 0, iparams[I_NEUMAIER] != 0
    exp_start, exp_scale, exp_power = (
        fparams[F_EXP_START],
        fparams[F_EXP_SCALE],
        fparams[F_EXP_POWER],
    )
    t_start, t_scale, t_power = fparams[F_TEMP_START], fparams[F_TEMP_SCALE], fparams[F_TEMP_POWER]
    eps_c, eps_p = fparams[F_EPS_C], fparams[F_EPS_P]
    u = _take(r, sbuf, spos)
    if u < 0.0:
        return -1, False
    visits = n_s[r, s]
    if visits < sched.shape[1]:
        boltz = u < sched[S_EXPLORE, visits]
    else:
        boltz = u < exp_start * (1.0 + visits / exp_scale) ** -exp_power
    if not boltz:
        if algo == CQL:
            if hist[r, s, 1] < k:
                boltz = True
            else:
                if eps_global:
                    visits_min = gmin[r, 0]
                else:
                    visits_min = n_sa[r, s, 0]
                    for a in range(1, width[r]):
                        if n_sa[r, s, a] < visits_min:
                            visits_min = n_sa[r, s, a]
                if visits_min < sched.shape[1]:
                    eps = sched[S_EPSILON, visits_min]
                else:
                    eps = eps_c * max(visits_min, 1) ** -eps_p
                action = _biased_play(
                    q, r, s, eps, hist, k, m, own, rest, stride[r], num_own[r],
                    width[r], sbuf, spos, positions, sample, best,
                )  # fmt: skip
                return action, False
        elif algo == JOINT_ACTION_Q:
            choice = _greedy_row(q, r, s, width[r], sbuf, spos, best)
            return (-1 if choice < 0 else own[r, choice]), False
        elif algo == DISTRIBUTED_Q and policy[r, s] >= 0:
            return policy[r, s], False
        else:
            n = _own_values(q, r, s, algo, own, num_own, width, vals)
            return _greedy(vals, n, r, sbuf, spos, best), False
    n = _own_values(q, r, s, algo, own, num_own, width, vals)
    if visits < sched.shape[1]:
        tau = sched[S_TEMPERATURE, visits]
    else:
        tau = t_start * (1.0 + visits / t_scale) ** -t_power
    return _boltzmann(vals, n, tau, neumaier, r, sbuf, spos, weights), True


@njit(cache=True, _nrt=False)
def _refill(r, rng, sbuf, spos, saved, block):
    """Robot r's stream ran dry at a draw: keep the draws read since `saved` (the decision
    restarts there) and append the next block, as `UniformStream` refills at that very draw."""
    keep = spos[r, 1] - saved
    for j in range(keep):
        sbuf[r, j] = sbuf[r, saved + j]
    for j in range(keep, keep + block):  # rng.random(block), one draw at a time
        sbuf[r, j] = rng.random()
    spos[r, 0] = 0
    spos[r, 1] = keep + block
    return 0


@njit(cache=True, _nrt=False)
def run(
    n_steps, fparams, iparams, sched,
    env_rows, widths, terminal, initial_cdf, optimal,
    env_rng, env_buf, ienv,
    rngs, sbuf, spos, explored,
    q, n_sa, n_s, hist, policy, gmin,
    own, rest, stride, num_own, width, team_strides,
    acc, facc, irows, frows, vals, weights, best, positions, sample, actions,
):  # fmt: skip
    """Up to `n_steps` steps of `TabularTeam.learn`; returns (steps done, rows written).

    A row is written whenever the step count reaches a multiple of the logging interval; with
    ``iparams[I_STOP_AT_LOG]`` the chunk ends there (the caller runs its callback).
    """
    algo = iparams[I_ALGO]
    m = iparams[I_M]
    eps_global = iparams[I_EPS_GLOBAL] != 0
    const_alpha = iparams[I_CONST_ALPHA] != 0
    has_optimal = iparams[I_HAS_OPTIMAL] != 0
    max_cycles, stop_at_log = iparams[I_MAX_CYCLES], iparams[I_STOP_AT_LOG] != 0
    log_interval, num_joint = iparams[I_LOG_INTERVAL], iparams[I_JOINT]
    block, env_block = iparams[I_BLOCK], iparams[I_ENV_BLOCK]
    gamma = fparams[F_GAMMA]
    omega, alpha, beta = fparams[F_OMEGA], fparams[F_ALPHA], fparams[F_BETA]
    hysteretic = algo == HYSTERETIC_Q
    num_robots = q.shape[0]
    rows = 0
    done = 0
    while done < n_steps:
        s = ienv[E_STATE]
        # ---------------------------------------------------------------- decisions
        for r in range(num_robots):
            saved = spos[r, 0]
            while True:
                action, was_explored = _decide(
                    fparams, iparams, sched, r, s, q, n_sa, n_s, hist, policy, gmin,
                    own, rest, stride, num_own, width, sbuf, spos, vals, weights, positions,
                    sample, best,
                )  # fmt: skip
                if action >= 0:
                    break
                saved = _refill(r, rngs[r], sbuf, spos, saved, block)
            actions[r] = action
            explored[r] = was_explored
            acc[A_DECISIONS] += 1
            if not explored[r]:
                acc[A_COORDINATED] += 1
        if algo == CENTRAL_Q:
            joint = actions[0]
        else:
            joint = 0
            for r in range(num_robots):
                joint += actions[r] * team_strides[r]
        # ---------------------------------------------------------------- env step
        key = s * num_joint + joint
        i = ienv[E_POS]
        if i == ienv[E_LEN]:
            for j in range(env_block):  # env_rng.random(env_block)
                env_buf[j] = env_rng.random()
            ienv[E_LEN] = env_block
            i = 0
        ienv[E_POS] = i + 1
        u = env_buf[i]
        o = 0
        w = widths[key]
        while o < w and env_rows[key, o, 0] <= u:
            o += 1
        s2 = np.int64(env_rows[key, o, 1])
        reward = env_rows[key, o, 2]
        collision = env_rows[key, o, 3] != 0.0
        ienv[E_STATE] = s2
        ienv[E_CYCLES] += 1
        ienv[E_COLLISION] = 1 if collision else 0
        ienv[E_RESET] = 0
        terminated = terminal[s2]
        truncated = (not terminated) and ienv[E_CYCLES] >= max_cycles
        if has_optimal and optimal[s, joint]:
            acc[A_OPTIMAL] += 1
        # ---------------------------------------------------------------- updates
        for r in range(num_robots):
            if algo == CQL or algo == JOINT_ACTION_Q or algo == CENTRAL_Q:  # noqa: SIM109
                c = joint
            else:
                c = own[r, joint]
            if algo == CQL and eps_global and n_sa[r, s, c] == gmin[r, 0]:
                gmin[r, 1] -= 1
                if gmin[r, 1] == 0:
                    n_sa[r, s, c] += 1
                    low, count = n_sa[r, 0, 0], 0
                    for x in range(n_sa.shape[1]):
                        for a in range(width[r]):
                            v = n_sa[r, x, a]
                            if v < low:
                                low, count = v, 1
                            elif v == low:
                                count += 1
                    n_sa[r, s, c] -= 1
                    gmin[r, 0], gmin[r, 1] = low, count
            if algo == DISTRIBUTED_Q:
                n_sa[r, s, c] += 1
                n_s[r, s] += 1
                before = q[r, s, 0]
                for a in range(1, width[r]):
                    if q[r, s, a] > before:
                        before = q[r, s, a]
                if terminated:
                    target = reward
                else:
                    top = q[r, s2, 0]
                    for a in range(1, width[r]):
                        if q[r, s2, a] > top:
                            top = q[r, s2, a]
                    target = reward + gamma * top
                if target > q[r, s, c]:
                    q[r, s, c] = target
                after = q[r, s, 0]
                for a in range(1, width[r]):
                    if q[r, s, a] > after:
                        after = q[r, s, a]
                if after > before or policy[r, s] < 0:
                    for a in range(width[r]):
                        vals[a] = q[r, s, a]
                    saved = spos[r, 0]
                    while True:
                        choice = _greedy(vals, width[r], r, sbuf, spos, best)
                        if choice >= 0:
                            break
                        saved = _refill(r, rngs[r], sbuf, spos, saved, block)
                    policy[r, s] = choice
            else:
                _observe(
                    q, n_sa, n_s, r, s, c, reward, s2, terminated, width[r], gamma,
                    const_alpha, alpha, omega, hysteretic, beta, sched,
                )  # fmt: skip
            if algo == CQL:
                start, length = hist[r, s, 0], hist[r, s, 1]
                if length < m:
                    at = start + length
                    hist[r, s, 2 + (at - m if at >= m else at)] = joint
                    hist[r, s, 1] = length + 1
                else:
                    hist[r, s, 2 + start] = joint
                    hist[r, s, 0] = start + 1 if start + 1 < m else 0
        # ---------------------------------------------------------------- bookkeeping
        facc[G_EPISODE_RETURN] += reward
        facc[G_CUMULATIVE] += reward
        acc[A_STEPS] += 1
        if collision:
            acc[A_COLLISIONS] += 1
        acc[A_TIMESTEPS] += 1
        done += 1
        if terminated or truncated:
            facc[G_RETURNS] += facc[G_EPISODE_RETURN]
            acc[A_EPISODES] += 1
            acc[A_TOTAL_EPISODES] += 1
            facc[G_EPISODE_RETURN] = 0.0
            i = ienv[E_POS]
            if i == ienv[E_LEN]:
                for j in range(env_block):  # env_rng.random(env_block)
                    env_buf[j] = env_rng.random()
                ienv[E_LEN] = env_block
                i = 0
            ienv[E_POS] = i + 1
            ienv[E_STATE] = _bisect_right(initial_cdf, env_buf[i])
            ienv[E_CYCLES] = 0
            ienv[E_COLLISION] = 0
            ienv[E_RESET] = 1
        if acc[A_TIMESTEPS] % log_interval == 0:
            for i in range(NUM_ACC):
                irows[rows, i] = acc[i]
            for i in range(NUM_FACC):
                frows[rows, i] = facc[i]
            rows += 1
            for i in range(A_TOTAL_EPISODES):
                acc[i] = 0
            facc[G_RETURNS] = 0.0
            if stop_at_log:
                break
    return done, rows
