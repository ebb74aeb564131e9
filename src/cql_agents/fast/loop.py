"""The numba kernel: the whole `TabularTeam.learn` loop on an exact-model topo_nav world.

`run` advances the env and every robot by up to `n_steps` learning steps and stops early at a
logging boundary when asked to (so a Python callback can run between chunks). It mirrors, draw
for draw and float operation for float operation, `TeamNavEnv.step`/`reset`, the learners of
`cql_agents.learners`, `cql_agents.bap` and the counters of `TabularTeam.learn`:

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
F_OMEGA, F_ALPHA, F_BETA, F_EPS_C, F_EPS_P = 7, 8, 9, 10, 11
NUM_FPARAMS = 12
# iparams
I_ALGO, I_K, I_M, I_EPS_GLOBAL, I_CONST_ALPHA, I_NEUMAIER, I_HAS_OPTIMAL = 0, 1, 2, 3, 4, 5, 6
I_MAX_CYCLES, I_STOP_AT_LOG, I_LOG_INTERVAL, I_JOINT = 7, 8, 9, 10
I_BLOCK, I_ENV_BLOCK, I_SPECULATE, I_REPLAY, I_TIE_VALUE = 11, 12, 13, 14, 15
NUM_IPARAMS = 16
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
    sbuf, spos, positions, sample, best,
):  # fmt: skip
    """`cql_agents.bap.biased_play` on robot r's row and history of state s."""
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
    visits = n_s[s, r]
    if visits < sched.shape[1]:
        boltz = u < sched[S_EXPLORE, visits]
    else:
        boltz = u < exp_start * (1.0 + visits / exp_scale) ** -exp_power
    if not boltz:
        if algo == CQL:
            if hist[s, r, 1] < k:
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


@njit(cache=True, _nrt=False)
def run(
    n_steps, fparams, iparams, sched,
    head, outcomes, rewards, initial_cdf, optimal,
    env_rng, env_buf, ienv,
    rngs, sbuf, spos, explored,
    q, n_sa, n_s, hist, policy, gmin, buffers, counters,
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
    speculate = iparams[I_SPECULATE]
    replay = iparams[I_REPLAY]
    joint_table = algo == CQL or algo == JOINT_ACTION_Q or algo == CENTRAL_Q  # noqa: SIM109
    head_cdf, head_next, head_reward, head_flags = head
    gamma = fparams[F_GAMMA]
    omega, alpha, beta = fparams[F_OMEGA], fparams[F_ALPHA], fparams[F_BETA]
    hysteretic = algo == HYSTERETIC_Q
    num_robots = q.shape[1]
    rows = 0
    done = 0
    while done < n_steps:
        s = ienv[E_STATE]
        if speculate == SPECULATE_ALL:  # the likely next state of every joint action
            for j in range(num_joint):
                guess = np.int64(head_next[s * num_joint + j])
                _prefetch_range(q, guess * q.strides[0], q.strides[0])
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
        key = s * num_joint + joint
        u = _env_uniform(env_rng, env_buf, ienv, env_block)
        if u < head_cdf[key]:  # the first outcome (the likeliest on the topo_nav worlds)
            s2, f = np.int64(head_next[key]), head_flags[key]
            reward = rewards[head_reward[key]]
        else:  # bisect_right: the first outcome whose cdf exceeds u (the last kept one's is 1.0)
            cdf, nxt, ridx, flags = outcomes
            o = 1
            while cdf[key, o] <= u:
                o += 1
            s2, f = np.int64(nxt[key, o]), flags[key, o]
            reward = rewards[ridx[key, o]]
        collision = (f & F_COLLISION) != 0
        ienv[E_STATE] = s2
        # what the next step reads, requested now: s2's record, first outcomes and optimal row
        _prefetch_range(q, s2 * q.strides[0], q.strides[0])
        _prefetch_range(
            head_cdf, s2 * num_joint * head_cdf.strides[0], num_joint * head_cdf.strides[0]
        )
        if has_optimal:
            _prefetch_range(optimal, s2 * num_joint, num_joint)
        ienv[E_CYCLES] += 1
        ienv[E_COLLISION] = 1 if collision else 0
        ienv[E_RESET] = 0
        terminated = (f & F_TERMINAL) != 0
        truncated = (not terminated) and ienv[E_CYCLES] >= max_cycles
        if has_optimal and optimal[s, joint]:
            acc[A_OPTIMAL] += 1
        # ---------------------------------------------------------------- updates
        for r in range(num_robots):
            c = joint if joint_table else own[r, joint]
            if algo == CQL and eps_global and n_sa[s, r, c] == gmin[r, 0]:
                gmin[r, 1] -= 1
                if gmin[r, 1] == 0:
                    n_sa[s, r, c] += 1
                    low, count = n_sa[0, r, 0], 0
                    for x in range(n_sa.shape[0]):
                        for a in range(width[r]):
                            v = n_sa[x, r, a]
                            if v < low:
                                low, count = v, 1
                            elif v == low:
                                count += 1
                    n_sa[s, r, c] -= 1
                    gmin[r, 0], gmin[r, 1] = low, count
            if algo == DISTRIBUTED_Q:
                n_sa[s, r, c] += 1
                n_s[s, r] += 1
                before = q[s, r, 0]
                for a in range(1, width[r]):
                    if q[s, r, a] > before:
                        before = q[s, r, a]
                if terminated:
                    target = reward
                else:
                    top = q[s2, r, 0]
                    for a in range(1, width[r]):
                        if q[s2, r, a] > top:
                            top = q[s2, r, a]
                    target = reward + gamma * top
                if target > q[s, r, c]:
                    q[s, r, c] = target
                after = q[s, r, 0]
                for a in range(1, width[r]):
                    if q[s, r, a] > after:
                        after = q[s, r, a]
                if after > before or policy[s, r] < 0:
                    for a in range(width[r]):
                        vals[a] = q[s, r, a]
                    saved = spos[r, 0]
                    while True:
                        choice = _greedy(vals, width[r], r, sbuf, spos, best)
                        if choice >= 0:
                            break
                        saved = _refill(r, rngs[r], sbuf, spos, saved, block)
                    policy[s, r] = choice
            else:
                n_sa[s, r, c] += 1
                n_s[s, r] += 1
                _learn(
                    q, n_sa, r, s, c, reward, s2, terminated, width[r], gamma,
                    const_alpha, alpha, omega, hysteretic, beta, sched,
                )  # fmt: skip
            if algo == CQL:
                start, length = np.int64(hist[s, r, 0]), np.int64(hist[s, r, 1])
                if length < m:
                    at = start + length
                    hist[s, r, 2 + (at - m if at >= m else at)] = joint
                    hist[s, r, 1] = length + 1
                else:
                    hist[s, r, 2 + start] = joint
                    hist[s, r, 0] = start + 1 if start + 1 < m else 0
            if replay > 0:
                _replay(
                    q, n_sa, r, s, joint, reward, s2, terminated, replay, buffers, counters,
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
            ienv[E_STATE] = _bisect_right(initial_cdf, u)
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
