"""The numba kernel: the whole `TabularTeam.learn` loop on an exact-model topo_nav world.

`run` advances the env and every robot by up to `n_steps` learning steps and stops early at a
logging boundary when asked to (so a Python callback can run between chunks). It mirrors, draw
for draw and float operation for float operation, `TeamNavEnv.step`/`reset` (and the belief
wrapper's `step`/`reset`), the learners of `cql_agents.learners`, `cql_agents.bap` and the
counters of `TabularTeam.learn`:

- the learners' state is one record per joint state ``s`` (see `state.state_records`), every
  robot's row side by side, so the decisions and updates at ``s`` touch a few adjacent cache
  lines (4 for CQL on the maze, 2 for the baselines): ``q[s, r, a]`` (float64), ``n_sa[s, r, a]``
  and ``n_s[s, r]`` (int32, int64 when a call could overflow that) and, for CQL, the history
  ring ``hist[s, r] = [start, length, entries...]`` (the narrowest int holding the joint
  actions), entry ``i`` (0 = oldest) at ``2 + (start + i) % m``; every robot ``r`` reads only
  its own ``[s, r]`` rows, its stream buffer and Generator ``rngs[r]``;
- the env reads its own Generator and buffer, and 16-byte outcome records (see
  `state.env_tables`): ``head`` holds each (state, joint action)'s first outcome, the likeliest
  (>= 0.81 on the maze), the rows of all of a state's joint actions adjacent; ``outcomes`` the
  full rows, read only when the draw falls past the first;
- the loop is bound by memory latency (the tables are larger than L2), so it asks for the next
  state's record, head rows and optimal-action row as soon as that state is known
  (`_prefetch`, a hint that never changes a result), and, before the joint action is known,
  for the records of its likely next states (``iparams[I_SPECULATE]``, chosen per algorithm by
  measurement in `state.SPECULATE`);
- a stream buffer holds ``spos[r, 1]`` draws of which ``spos[r, 0]`` are read; it is refilled
  with the next `BLOCK` draws of the robot's Generator (``rng.random()`` one at a time, the same
  values as ``rng.random(BLOCK)``) exactly when the Python `UniformStream` would be;
- schedules at visit counts below ``sched.shape[1]`` are looked up in tables the schedule objects
  computed (see `state.schedule_tables`), larger counts use the same ``pow`` expression;
- experience replay (`_replay`): each robot's ring of its last transitions, ``buffers[f][r, slot]``
  (one array per field) and ``counters[r] = [added, draws]``, replayed in the Weyl order of
  `cql_agents.replay` (no random draws), so the replayed updates repeat the Python ones exactly;
  the order being known ahead, it requests the next step's replayed records and the ring entries
  of the step after (CQL on the maze, CPU steps/s: 585-617k against 450k without, busy machine);
- `_decide`, `_biased_play` and `_learn` are inlined by numba itself (``inline="always"``, at
  the Numba IR level, before LLVM): measured on the maze, CQL +30% CPU steps/s, IndependentQ
  +50%, CentralQ +60%, compiling ~1 s longer;
- with ``iparams[I_BELIEF]``, `BeliefStateWrapper`'s sensor and exact filter run after every env
  step and reset (`_belief_step`, `_belief_reset`): the sensor's own Generator and 1024-draw
  buffer, the factored filter's per-robot blocks with the products added in the wrapper's
  order, the joint (sparse) fallback on preallocated support arrays (entries merged in input
  order through a state-indexed slot table, then sorted), and an error flag where the wrapper
  would restart a belief of zero likelihood. The learners key on the most likely state
  (``key``), the env and the optimal-action counter on the true state (``s``); on a bare world
  ``key`` is ``s`` and no belief code runs (measured: no loss on the bare maze);
- `evaluate` runs Monte-Carlo episodes of `predict` (`_decide` with ``explore=False``);
- every function is compiled with ``_nrt=False``: no reference counting in the loop (it was a
  third of the run time), so nothing here allocates; the caller passes the scratch arrays.
"""

from __future__ import annotations

import math

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

# algorithms (the learner classes of cql_agents.learners)
CQL, JOINT_ACTION_Q, CENTRAL_Q, INDEPENDENT_Q, DISTRIBUTED_Q, HYSTERETIC_Q = range(6)

# fparams
F_GAMMA, F_EXP_START, F_EXP_SCALE, F_EXP_POWER = 0, 1, 2, 3
F_TEMP_START, F_TEMP_SCALE, F_TEMP_POWER = 4, 5, 6
F_OMEGA, F_ALPHA, F_BETA, F_EPS_C, F_EPS_P, F_NOISE = 7, 8, 9, 10, 11, 12
NUM_FPARAMS = 13
# iparams
I_ALGO, I_K, I_M, I_EPS_GLOBAL, I_CONST_ALPHA, I_NEUMAIER, I_HAS_OPTIMAL = 0, 1, 2, 3, 4, 5, 6
I_MAX_CYCLES, I_STOP_AT_LOG, I_LOG_INTERVAL, I_JOINT = 7, 8, 9, 10
I_BLOCK, I_ENV_BLOCK, I_SPECULATE, I_REPLAY, I_TIE_VALUE = 11, 12, 13, 14, 15
I_BELIEF, I_FACTORED, I_SENSOR_BLOCK = 16, 17, 18
NUM_IPARAMS = 19
# iparams[I_SPECULATE]: which next states' records to request before the joint action is known
SPECULATE_NONE, SPECULATE_LAST, SPECULATE_ALL = 0, 1, 2
# env integer state
E_POS, E_LEN, E_STATE, E_CYCLES, E_COLLISION, E_RESET = 0, 1, 2, 3, 4, 5
# interval counters (acc) and row columns
A_STEPS, A_DECISIONS, A_COORDINATED, A_OPTIMAL, A_COLLISIONS, A_EPISODES = 0, 1, 2, 3, 4, 5
A_TOTAL_EPISODES, A_TIMESTEPS = 6, 7
NUM_ACC = 8
G_RETURNS, G_EPISODE_RETURN, G_CUMULATIVE = 0, 1, 2
NUM_FACC = 3
# the belief wrapper: its constant tables (`state.BELIEF_TABLES`, the names of
# `BeliefStateWrapper.filter_tables`, then the model's next states and probabilities) ...
(
    T_BLOCKS, T_BLOCK_PTR, T_BLOCK_READING, T_BLOCK_ROW, T_BLOCK_BASE, T_ALLOWED,
    T_ALLOWED_COUNT, T_LIKELIHOOD, T_NEAR_TERMINAL, T_MARGINALS, T_NEIGHBOURS,
    T_NEIGHBOUR_COUNT, T_TERMINAL, T_INITIAL_STATES, T_INITIAL_PROBS, T_POSE_STRIDES,
    T_POSE_COUNTS, T_ACTION_STRIDES, T_ACTION_COUNTS, T_NEXT_STATES, T_NEXT_PROBS,
) = range(21)  # fmt: skip
# ... its state and scratch arrays (`state.belief_state`): the sensor's uniform buffer, the
# integers below, factored values (N, depth) and totals, readings (2, N: current, new), the
# joint support's states and probabilities, and scratch
(
    S_BUFFER, S_INTS, S_VALS, S_SUMS, S_READINGS, S_STATES, S_PROBS, S_POST, S_ROWS,
    S_DIGITS, S_ENTRY_STATES, S_ENTRY_WEIGHTS, S_SLOT,
) = range(13)  # fmt: skip
# ... and its integers: sensor buffer read / held, joint mode, support size, MLS, error flag
B_POS, B_LEN, B_JOINT, B_COUNT, B_MLS, B_ERROR = 0, 1, 2, 3, 4, 5
NUM_BINTS = 6
# bits of an outcome's flags (see state.env_tables)
F_COLLISION, F_TERMINAL = 1, 2
WEYL, WEYL_MASK = 2654435769, (1 << 32) - 1  # cql_agents.replay's slot sequence
PREFETCH_LINES = 8  # at most this many cache lines of one table a step
# rows of the schedule tables: value at visit count n, computed by Python (see state.py)
S_EXPLORE, S_TEMPERATURE, S_STEP, S_EPSILON = 0, 1, 2, 3


@intrinsic
def _prefetch(typingctx, array, offset):
    """Ask for the cache line holding byte `offset` of `array`'s data (``prefetcht0``: a hint,
    never a fault, so an offset past the end is harmless)."""
    if not isinstance(array, types.Array) or not isinstance(offset, types.Integer):
        return None

    def codegen(context, builder, signature, args):
        data = context.make_array(signature.args[0])(context, builder, args[0]).data
        byte = ir.IntType(8).as_pointer()
        i32 = ir.IntType(32)
        fn = builder.module.declare_intrinsic(  # mangled by llvmlite for its LLVM version
            "llvm.prefetch", [byte], ir.FunctionType(ir.VoidType(), [byte, i32, i32, i32])
        )
        address = builder.gep(builder.bitcast(data, byte), [args[1]])
        builder.call(fn, [address, i32(0), i32(3), i32(1)])  # read, keep in all levels, data
        return context.get_dummy_value()

    return types.void(array, offset), codegen


@njit(cache=True, _nrt=False)
def _prefetch_range(array, start, size):
    """Prefetch the lines holding bytes ``start .. start + size - 1`` of `array`'s data (those
    of the first ``64 * PREFETCH_LINES`` bytes when there are more)."""
    size = min(size, 64 * PREFETCH_LINES)
    for offset in range(start, start + size, 64):
        _prefetch(array, offset)
    _prefetch(array, start + size - 1)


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
def _env_uniform(env_rng, env_buf, ienv, env_block):
    """`TeamNavEnv._uniform`: the next buffered draw, refilled with ``env_rng.random(env_block)``
    (one draw at a time, the same values) when the buffer is used up."""
    i = ienv[E_POS]
    if i == ienv[E_LEN]:
        for j in range(env_block):
            env_buf[j] = env_rng.random()
        ienv[E_LEN] = env_block
        i = 0
    ienv[E_POS] = i + 1
    return env_buf[i]


@njit(cache=True, _nrt=False, inline="always")
def _env_step(s, joint, num_joint, head, outcomes, rewards, env_rng, env_buf, ienv, env_block):
    """`TeamNavEnv.step`'s outcome of `joint` in `s`: (next state, flags, reward)."""
    head_cdf, head_next, head_reward, head_flags = head
    row = s * num_joint + joint
    u = _env_uniform(env_rng, env_buf, ienv, env_block)
    if u < head_cdf[row]:  # the first outcome (the likeliest on the topo_nav worlds)
        return np.int64(head_next[row]), head_flags[row], rewards[head_reward[row]]
    # bisect_right: the first outcome whose cdf exceeds u (the last kept one's is 1.0)
    cdf, nxt, ridx, flags = outcomes
    o = 1
    while cdf[row, o] <= u:
        o += 1
    return np.int64(nxt[row, o]), flags[row, o], rewards[ridx[row, o]]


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
                vals[b] = q[s, r, b]
        else:  # max over each own action's group, in joint order (finite values)
            for b in range(n):
                vals[b] = -np.inf
            for a in range(width[r]):
                b = own[r, a]
                if q[s, r, a] > vals[b]:
                    vals[b] = q[s, r, a]
    else:
        for b in range(n):
            vals[b] = q[s, r, b]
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


@njit(cache=True, _nrt=False, inline="always")
def _biased_play(
    q, r, s, eps, hist, k, m, own, rest, stride, n_own, width, by_value,
    sbuf, spos, positions, sample, best, respond,
):  # fmt: skip
    """`cql_agents.bap.biased_play` on robot r's row and history of state s (``respond=False``:
    `predict`'s decision, the row's best joint action when the sample holds no eps-optimal
    one)."""
    top = q[s, r, 0]
    for a in range(1, width):
        if q[s, r, a] > top:
            top = q[s, r, a]
    threshold = top - eps
    length = np.int64(hist[s, r, 1])
    for i in range(length):
        positions[i] = i
    for i in range(k):
        u = _take(r, sbuf, spos)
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
    if by_value and count > 1:  # ties: the own actions of the row's best joint action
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
    u = _take(r, sbuf, spos)
    return -1 if u < 0.0 else best[int(u * count)]


@njit(cache=True, _nrt=False, inline="always")
def _learn(
    q, n_sa, r, s, c, reward, s2, terminated, width, gamma, const_alpha, alpha, omega,
    hysteretic, beta, sched,
):  # fmt: skip
    """`TabularLearner._learn`: eq. 5 on column c at the step size of its current count."""
    if terminated:
        target = reward
    else:
        best = q[s2, r, 0]
        for a in range(1, width):
            if q[s2, r, a] > best:
                best = q[s2, r, a]
        target = reward + gamma * best
    delta = target - q[s, r, c]
    if hysteretic and not delta >= 0:
        rate = beta
    elif const_alpha:
        rate = alpha
    elif n_sa[s, r, c] < sched.shape[1]:
        rate = sched[S_STEP, n_sa[s, r, c]]
    else:
        rate = n_sa[s, r, c] ** -omega
    q[s, r, c] += rate * delta


@njit(cache=True, _nrt=False, inline="always")
def _weyl_slot(d, size):
    """`ReplayBuffer.slots`: the slot of replay number `d` in a ring holding `size` (uint64)
    entries."""
    h = (np.uint64(d & WEYL_MASK) * np.uint64(WEYL)) & np.uint64(WEYL_MASK)
    return np.int64((h * size) >> np.uint64(32))


@njit(cache=True, _nrt=False)
def _replay(
    q, n_sa, r, s, joint, reward, s2, terminated, replay, buffers, counters, own, width,
    joint_table, gamma, const_alpha, alpha, omega, hysteretic, beta, sched,
):  # fmt: skip
    """`TabularLearner._replay` (`cql_agents.replay`): keep the transition in robot r's ring,
    then eq. 5 on the next `replay` slots of the Weyl sequence."""
    b_s, b_joint, b_reward, b_s2, b_term = buffers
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
        _learn(
            q, n_sa, r, x, c, b_reward[r, i], np.int64(b_s2[r, i]), b_term[r, i], width,
            gamma, const_alpha, alpha, omega, hysteretic, beta, sched,
        )  # fmt: skip
    counters[r, 1] = draws + replay
    # hints for the next two steps (the ring may hold one and two more by then): the records
    # of the next step's replayed states, and the ring entries of the step after
    width_bytes = q.strides[0]
    size = np.uint64(min(added + 2, capacity))
    for d in range(draws + replay, draws + 2 * replay):
        i = _weyl_slot(d, size)
        _prefetch_range(q, np.int64(b_s[r, i]) * width_bytes, width_bytes)
        _prefetch_range(q, np.int64(b_s2[r, i]) * width_bytes, width_bytes)
    size = np.uint64(min(added + 3, capacity))
    for d in range(draws + 2 * replay, draws + 3 * replay):
        at = r * capacity + _weyl_slot(d, size)
        _prefetch(b_s, at * b_s.itemsize)
        _prefetch(b_s2, at * b_s2.itemsize)
        _prefetch(b_joint, at * b_joint.itemsize)
        _prefetch(b_reward, at * b_reward.itemsize)
        _prefetch(b_term, at * b_term.itemsize)


@njit(cache=True, _nrt=False)
def _greedy_row(q, r, s, n, sbuf, spos, best):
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
    u = _take(r, sbuf, spos)
    return -1 if u < 0.0 else best[int(u * count)]


@njit(cache=True, _nrt=False, inline="always")
def _decide(
    fparams, iparams, sched, r, s, q, n_sa, n_s, hist, policy, gmin, own, rest, stride,
    num_own, width, sbuf, spos, vals, weights, positions, sample, best, explore,
):  # fmt: skip
    """`TabularLearner.act(s, None, explore)`: (own action or -1 if out of draws, explored).

    ``explore=False`` is `predict`'s decision: no exploration draw, and CQL's states with too
    little history play greedily instead of exploring.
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
    visits = n_s[s, r]
    boltz = False
    if explore:
        u = _take(r, sbuf, spos)
        if u < 0.0:
            return -1, False
        if visits < sched.shape[1]:
            boltz = u < sched[S_EXPLORE, visits]
        else:
            boltz = u < exp_start * (1.0 + visits / exp_scale) ** -exp_power
    if not boltz:
        if algo == CQL:
            if hist[s, r, 1] < k:
                if not explore:  # `CoordinatedQLearner._exploit` when predicting
                    n = _own_values(q, r, s, algo, own, num_own, width, vals)
                    return _greedy(vals, n, r, sbuf, spos, best), False
                boltz = True
            else:
                if eps_global:
                    visits_min = gmin[r, 0]
                else:
                    visits_min = n_sa[s, r, 0]
                    for a in range(1, width[r]):
                        if n_sa[s, r, a] < visits_min:
                            visits_min = n_sa[s, r, a]
                if visits_min < sched.shape[1]:
                    eps = sched[S_EPSILON, visits_min]
                else:
                    eps = eps_c * max(visits_min, 1) ** -eps_p
                action = _biased_play(
                    q, r, s, eps, hist, k, m, own, rest, stride[r], num_own[r],
                    width[r], iparams[I_TIE_VALUE] != 0, sbuf, spos, positions, sample, best,
                    explore,
                )  # fmt: skip
                return action, False
        elif algo == JOINT_ACTION_Q:
            choice = _greedy_row(q, r, s, width[r], sbuf, spos, best)
            return (-1 if choice < 0 else own[r, choice]), False
        elif algo == DISTRIBUTED_Q and policy[s, r] >= 0:
            return policy[s, r], False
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


# ---------------------------------------------------------------------- the belief wrapper
# `BeliefStateWrapper`'s sensor and exact filter (`topo_nav_env.wrappers.belief`), repeated
# operation for operation. Its constant tables `tab` are the wrapper's `filter_tables()` (in
# `state.BELIEF_TABLES` order), its state `bel` the arrays of `state.belief_state`.


@njit(cache=True, _nrt=False)
def _sensor_uniform(rng, buf, ibel, block):
    """The wrapper's next sensor uniform: its buffer refilled with ``rng.random(block)``."""
    i = ibel[B_POS]
    if i == ibel[B_LEN]:
        for j in range(block):
            buf[j] = rng.random()
        ibel[B_LEN] = block
        i = 0
    ibel[B_POS] = i + 1
    return buf[i]


@njit(cache=True, _nrt=False)
def _sense(state, noise, block, tab, rng, bel):
    """`BeliefStateWrapper._sense` of joint state `state` into ``bel`` readings[1] (one uniform
    per robot in robot order, none without noise)."""
    neighbours, neighbour_count = tab[T_NEIGHBOURS], tab[T_NEIGHBOUR_COUNT]
    pose_strides, pose_counts = tab[T_POSE_STRIDES], tab[T_POSE_COUNTS]
    buf, ibel, readings = bel[S_BUFFER], bel[S_INTS], bel[S_READINGS]
    for k in range(pose_strides.shape[0]):
        pose = (state // pose_strides[k]) % pose_counts[k]
        if noise != 0.0:
            u = _sensor_uniform(rng, buf, ibel, block)
            if u < noise:
                n = neighbour_count[k, pose]
                if n > 0:
                    pose = neighbours[k, pose, min(int(u / noise * n), n - 1)]
        readings[1, k] = pose


@njit(cache=True, _nrt=False)
def _joint_likelihood(state, tab, readings):
    """``O(z | state)``: the robots' likelihoods multiplied in robot order (0 if any is 0)."""
    allowed, allowed_count, likelihood = tab[T_ALLOWED], tab[T_ALLOWED_COUNT], tab[T_LIKELIHOOD]
    pose_strides, pose_counts = tab[T_POSE_STRIDES], tab[T_POSE_COUNTS]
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
def _normalise_joint(count, tab, bel):
    """`_set_joint`'s end: drop zero weights of the (ascending) support, divide by the total
    added in order, the most likely state is the first largest weight."""
    ibel, jstates, jprobs = bel[S_INTS], bel[S_STATES], bel[S_PROBS]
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
def _merge_joint(m, tab, bel):
    """`_merge` + `_normalise_joint` of the m weighted entries in ``bel`` (pstates, pw): each
    state's weights added in entry order (from its first), the states sorted ascending."""
    ibel, jstates, jprobs = bel[S_INTS], bel[S_STATES], bel[S_PROBS]
    pstates, pw, slot = bel[S_ENTRY_STATES], bel[S_ENTRY_WEIGHTS], bel[S_SLOT]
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
    _normalise_joint(count, tab, bel)


@njit(cache=True, _nrt=False)
def _joint_step(joint, terminated, tab, bel):
    """`BeliefStateWrapper._joint_step`: predict the sparse belief through the model's rows,
    keep the positive weights agreeing with the termination flag, correct, merge."""
    terminal, next_states, next_probs = tab[T_TERMINAL], tab[T_NEXT_STATES], tab[T_NEXT_PROBS]
    ibel, readings = bel[S_INTS], bel[S_READINGS]
    jstates, jprobs = bel[S_STATES], bel[S_PROBS]
    pstates, pw = bel[S_ENTRY_STATES], bel[S_ENTRY_WEIGHTS]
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
    _merge_joint(m, tab, bel)


@njit(cache=True, _nrt=False)
def _finish_factored(terminated, conditioned, tab, bel):
    """`BeliefStateWrapper._finish_factored` on the posterior in ``bel`` (vals, sums, readings
    [0]): the termination conditioning (joint support when it removes mass) and the MLS."""
    allowed, allowed_count = tab[T_ALLOWED], tab[T_ALLOWED_COUNT]
    near_terminal, terminal = tab[T_NEAR_TERMINAL], tab[T_TERMINAL]
    pose_strides = tab[T_POSE_STRIDES]
    ibel, vals, sums, readings = bel[S_INTS], bel[S_VALS], bel[S_SUMS], bel[S_READINGS]
    jstates, jprobs, digits = bel[S_STATES], bel[S_PROBS], bel[S_DIGITS]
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
                _normalise_joint(kept, tab, bel)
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
    blocks, block_ptr, block_row = tab[T_BLOCKS], tab[T_BLOCK_PTR], tab[T_BLOCK_ROW]
    block_reading, block_base = tab[T_BLOCK_READING], tab[T_BLOCK_BASE]
    pose_counts = tab[T_POSE_COUNTS]
    action_strides, action_counts = tab[T_ACTION_STRIDES], tab[T_ACTION_COUNTS]
    ibel, vals, sums, readings = bel[S_INTS], bel[S_VALS], bel[S_SUMS], bel[S_READINGS]
    post, rows = bel[S_POST], bel[S_ROWS]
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
def _belief_step(s2, joint, terminated, noise, block, tab, rng, bel):
    """`BeliefStateWrapper.step`'s sensing and filtering after the base env reached `s2`."""
    _sense(s2, noise, block, tab, rng, bel)
    if bel[S_INTS][B_JOINT] == 0:
        _factored_step(joint, terminated, tab, bel)
    else:
        readings = bel[S_READINGS]
        for k in range(readings.shape[1]):
            readings[0, k] = readings[1, k]
        _joint_step(joint, terminated, tab, bel)


@njit(cache=True, _nrt=False)
def _belief_reset(s, noise, block, factored, tab, rng, bel):
    """`BeliefStateWrapper.reset` (no seed, no options) after the base env reset to `s`."""
    allowed, allowed_count = tab[T_ALLOWED], tab[T_ALLOWED_COUNT]
    likelihood, marginals = tab[T_LIKELIHOOD], tab[T_MARGINALS]
    _sense(s, noise, block, tab, rng, bel)
    ibel, vals, sums, readings = bel[S_INTS], bel[S_VALS], bel[S_SUMS], bel[S_READINGS]
    n, depth = vals.shape
    for k in range(n):
        readings[0, k] = readings[1, k]
    if factored:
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
        initial_states, initial_probs = tab[T_INITIAL_STATES], tab[T_INITIAL_PROBS]
        pstates, pw = bel[S_ENTRY_STATES], bel[S_ENTRY_WEIGHTS]
        m = 0
        for i in range(initial_states.shape[0]):
            if initial_probs[i] > 0:
                pstates[m] = initial_states[i]
                pw[m] = initial_probs[i] * _joint_likelihood(initial_states[i], tab, readings)
                m += 1
        _merge_joint(m, tab, bel)


@njit(cache=True, _nrt=False)
def run(
    n_steps, fparams, iparams, sched,
    head, outcomes, rewards, initial_cdf, optimal,
    env_rng, env_buf, ienv, tab, sensor_rng, bel,
    rngs, sbuf, spos, explored,
    q, n_sa, n_s, hist, policy, gmin, buffers, counters,
    own, rest, stride, num_own, width, team_strides,
    acc, facc, irows, frows, vals, weights, best, positions, sample, actions,
):  # fmt: skip
    """Up to `n_steps` steps of `TabularTeam.learn`; returns (steps done, rows written).

    A row is written whenever the step count reaches a multiple of the logging interval; with
    ``iparams[I_STOP_AT_LOG]`` the chunk ends there (the caller runs its callback).

    ``s`` is the base env's true state (it steps the env and indexes `optimal`), ``key`` the
    learners' state: ``s`` itself, or with ``iparams[I_BELIEF]`` the most likely state of the
    belief wrapper's filter (`tab`, `sensor_rng`, `bel`; stubs otherwise), which runs after
    every env step and reset. A filter error (a reading of zero likelihood) ends the call at
    that step, before its updates, with ``bel[S_INTS][B_ERROR]`` set.
    """
    algo = iparams[I_ALGO]
    m = iparams[I_M]
    eps_global = iparams[I_EPS_GLOBAL] != 0
    const_alpha = iparams[I_CONST_ALPHA] != 0
    has_optimal = iparams[I_HAS_OPTIMAL] != 0
    max_cycles, stop_at_log = iparams[I_MAX_CYCLES], iparams[I_STOP_AT_LOG] != 0
    log_interval, num_joint = iparams[I_LOG_INTERVAL], iparams[I_JOINT]
    block, env_block = iparams[I_BLOCK], iparams[I_ENV_BLOCK]
    speculate = iparams[I_SPECULATE]
    replay = iparams[I_REPLAY]
    joint_table = algo == CQL or algo == JOINT_ACTION_Q or algo == CENTRAL_Q  # noqa: SIM109
    head_cdf, head_next, head_reward, head_flags = head
    gamma = fparams[F_GAMMA]
    omega, alpha, beta = fparams[F_OMEGA], fparams[F_ALPHA], fparams[F_BETA]
    hysteretic = algo == HYSTERETIC_Q
    num_robots = q.shape[1]
    has_belief, factored = iparams[I_BELIEF] != 0, iparams[I_FACTORED] != 0
    noise, sensor_block = fparams[F_NOISE], iparams[I_SENSOR_BLOCK]
    ibel = bel[S_INTS]
    rows = 0
    done = 0
    while done < n_steps:
        s = ienv[E_STATE]
        key = ibel[B_MLS] if has_belief else s
        if speculate == SPECULATE_ALL:  # the likely next state of every joint action
            for j in range(num_joint):
                guess = np.int64(head_next[s * num_joint + j])
                _prefetch_range(q, guess * q.strides[0], q.strides[0])
        # ---------------------------------------------------------------- decisions
        for r in range(num_robots):
            saved = spos[r, 0]
            while True:
                action, was_explored = _decide(
                    fparams, iparams, sched, r, key, q, n_sa, n_s, hist, policy, gmin,
                    own, rest, stride, num_own, width, sbuf, spos, vals, weights, positions,
                    sample, best, True,
                )  # fmt: skip
                if action >= 0:
                    break
                saved = _refill(r, rngs[r], sbuf, spos, saved, block)
            actions[r] = action
            explored[r] = was_explored
            if speculate == SPECULATE_LAST and r == num_robots - 2:
                # all but the last robot have chosen: the likely next state of each joint
                # action still possible, requested while the last robot decides
                partial = s * num_joint
                for x in range(r + 1):
                    partial += actions[x] * team_strides[x]
                for b in range(num_own[r + 1]):
                    guess = np.int64(head_next[partial + b * team_strides[r + 1]])
                    _prefetch_range(q, guess * q.strides[0], q.strides[0])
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
        s2, f, reward = _env_step(
            s, joint, num_joint, head, outcomes, rewards, env_rng, env_buf, ienv, env_block
        )
        collision = (f & F_COLLISION) != 0
        terminated = (f & F_TERMINAL) != 0
        if has_belief:  # the wrapper senses s2 and filters
            _belief_step(s2, joint, terminated, noise, sensor_block, tab, sensor_rng, bel)
            if ibel[B_ERROR] != 0:
                ienv[E_STATE] = s2
                break
            key2 = ibel[B_MLS]
        else:
            key2 = s2
        ienv[E_STATE] = s2
        # what the next step reads, requested now: key2's record, s2's first outcomes and
        # optimal row
        _prefetch_range(q, key2 * q.strides[0], q.strides[0])
        _prefetch_range(
            head_cdf, s2 * num_joint * head_cdf.strides[0], num_joint * head_cdf.strides[0]
        )
        if has_optimal:
            _prefetch_range(optimal, s2 * num_joint, num_joint)
        ienv[E_CYCLES] += 1
        ienv[E_COLLISION] = 1 if collision else 0
        ienv[E_RESET] = 0
        truncated = (not terminated) and ienv[E_CYCLES] >= max_cycles
        if has_optimal and optimal[s, joint]:
            acc[A_OPTIMAL] += 1
        # ---------------------------------------------------------------- updates
        for r in range(num_robots):
            c = joint if joint_table else own[r, joint]
            if algo == CQL and eps_global and n_sa[key, r, c] == gmin[r, 0]:
                gmin[r, 1] -= 1
                if gmin[r, 1] == 0:
                    n_sa[key, r, c] += 1
                    low, count = n_sa[0, r, 0], 0
                    for x in range(n_sa.shape[0]):
                        for a in range(width[r]):
                            v = n_sa[x, r, a]
                            if v < low:
                                low, count = v, 1
                            elif v == low:
                                count += 1
                    n_sa[key, r, c] -= 1
                    gmin[r, 0], gmin[r, 1] = low, count
            if algo == DISTRIBUTED_Q:
                n_sa[key, r, c] += 1
                n_s[key, r] += 1
                before = q[key, r, 0]
                for a in range(1, width[r]):
                    if q[key, r, a] > before:
                        before = q[key, r, a]
                if terminated:
                    target = reward
                else:
                    top = q[key2, r, 0]
                    for a in range(1, width[r]):
                        if q[key2, r, a] > top:
                            top = q[key2, r, a]
                    target = reward + gamma * top
                if target > q[key, r, c]:
                    q[key, r, c] = target
                after = q[key, r, 0]
                for a in range(1, width[r]):
                    if q[key, r, a] > after:
                        after = q[key, r, a]
                if after > before or policy[key, r] < 0:
                    for a in range(width[r]):
                        vals[a] = q[key, r, a]
                    saved = spos[r, 0]
                    while True:
                        choice = _greedy(vals, width[r], r, sbuf, spos, best)
                        if choice >= 0:
                            break
                        saved = _refill(r, rngs[r], sbuf, spos, saved, block)
                    policy[key, r] = choice
            else:
                n_sa[key, r, c] += 1
                n_s[key, r] += 1
                _learn(
                    q, n_sa, r, key, c, reward, key2, terminated, width[r], gamma,
                    const_alpha, alpha, omega, hysteretic, beta, sched,
                )  # fmt: skip
            if algo == CQL:
                start, length = np.int64(hist[key, r, 0]), np.int64(hist[key, r, 1])
                if length < m:
                    at = start + length
                    hist[key, r, 2 + (at - m if at >= m else at)] = joint
                    hist[key, r, 1] = length + 1
                else:
                    hist[key, r, 2 + start] = joint
                    hist[key, r, 0] = start + 1 if start + 1 < m else 0
            if replay > 0:
                _replay(
                    q, n_sa, r, key, joint, reward, key2, terminated, replay, buffers, counters,
                    own, width[r], joint_table, gamma, const_alpha, alpha, omega, hysteretic,
                    beta, sched,
                )  # fmt: skip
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
            u = _env_uniform(env_rng, env_buf, ienv, env_block)
            s = _bisect_right(initial_cdf, u)
            ienv[E_STATE] = s
            ienv[E_CYCLES] = 0
            ienv[E_COLLISION] = 0
            ienv[E_RESET] = 1
            if has_belief:
                _belief_reset(s, noise, sensor_block, factored, tab, sensor_rng, bel)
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


@njit(cache=True, _nrt=False)
def evaluate(
    episodes, fparams, iparams, sched,
    head, outcomes, rewards, initial_cdf,
    env_rng, env_buf, ienv, tab, sensor_rng, bel,
    rngs, sbuf, spos, explored,
    q, n_sa, n_s, hist, policy, gmin,
    own, rest, stride, num_own, width, team_strides,
    returns, counts, vals, weights, best, positions, sample, actions,
):  # fmt: skip
    """`episodes` episodes of `TabularTeam.predict` (`state.evaluate_compiled`): exploration
    off, the predict streams in `rngs`/`sbuf`/`spos`, the tables only read. The first episode
    starts from the env's current state (just reset), the others from a reset. Episode e
    writes ``returns[e] = (discounted return at fparams[F_GAMMA], return)`` and
    ``counts[e] = (terminated, steps with a collision, length)``. Returns the episodes done
    (fewer after a filter error, see `run`)."""
    algo = iparams[I_ALGO]
    max_cycles, num_joint = iparams[I_MAX_CYCLES], iparams[I_JOINT]
    block, env_block = iparams[I_BLOCK], iparams[I_ENV_BLOCK]
    has_belief, factored = iparams[I_BELIEF] != 0, iparams[I_FACTORED] != 0
    noise, sensor_block = fparams[F_NOISE], iparams[I_SENSOR_BLOCK]
    gamma = fparams[F_GAMMA]
    ibel = bel[S_INTS]
    num_robots = q.shape[1]
    for e in range(episodes):
        if e > 0:
            s = _bisect_right(initial_cdf, _env_uniform(env_rng, env_buf, ienv, env_block))
            ienv[E_STATE], ienv[E_CYCLES], ienv[E_COLLISION], ienv[E_RESET] = s, 0, 0, 1
            if has_belief:
                _belief_reset(s, noise, sensor_block, factored, tab, sensor_rng, bel)
                if ibel[B_ERROR] != 0:
                    return e
        total, discounted, discount = 0.0, 0.0, 1.0
        collisions, length, terminated = 0, 0, False
        while True:
            s = ienv[E_STATE]
            key = ibel[B_MLS] if has_belief else s
            for r in range(num_robots):
                saved = spos[r, 0]
                while True:
                    action, was_explored = _decide(
                        fparams, iparams, sched, r, key, q, n_sa, n_s, hist, policy, gmin,
                        own, rest, stride, num_own, width, sbuf, spos, vals, weights, positions,
                        sample, best, False,
                    )  # fmt: skip
                    if action >= 0:
                        break
                    saved = _refill(r, rngs[r], sbuf, spos, saved, block)
                actions[r] = action
                explored[r] = was_explored
            if algo == CENTRAL_Q:
                joint = actions[0]
            else:
                joint = 0
                for r in range(num_robots):
                    joint += actions[r] * team_strides[r]
            s2, f, reward = _env_step(
                s, joint, num_joint, head, outcomes, rewards, env_rng, env_buf, ienv, env_block
            )
            terminated = (f & F_TERMINAL) != 0
            collision = (f & F_COLLISION) != 0
            if has_belief:
                _belief_step(s2, joint, terminated, noise, sensor_block, tab, sensor_rng, bel)
                if ibel[B_ERROR] != 0:
                    return e
            ienv[E_STATE] = s2
            ienv[E_CYCLES] += 1
            ienv[E_COLLISION] = 1 if collision else 0
            ienv[E_RESET] = 0
            total += reward
            discounted += discount * reward
            discount *= gamma
            collisions += 1 if collision else 0
            length += 1
            if terminated or ienv[E_CYCLES] >= max_cycles:
                break
        returns[e, 0], returns[e, 1] = discounted, total
        counts[e, 0], counts[e, 1], counts[e, 2] = 1 if terminated else 0, collisions, length
    return episodes
