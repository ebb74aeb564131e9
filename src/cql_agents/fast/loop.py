"""The numba kernel: the whole `TabularTeam.learn` loop on a topo_nav world.

`run` advances the env and every robot by up to `n_steps` learning steps and stops early at a
logging boundary when asked to (so a Python callback can run between chunks). It mirrors, draw
for draw and float operation for float operation, `TeamNavEnv.step`/`reset` (and the belief
wrapper's `step`/`reset`), the learners of `cql_agents.learners`, `cql_agents.bap` and the
counters of `TabularTeam.learn`. Its arguments are grouped by meaning in the named tuples below
(numba passes them as structs, `state.py` builds them): `Hyper`, `Env`, `Belief`, `Streams`,
`Learners`, `Layout`, `Progress`, `Scratch`.

- the learners' state is one record per state key (the joint state, or with sparse tables its
  number in order of first sight, `Keys`, `_numbered`; CQL's and JointActionQ's robots share
  one table, a robot axis of stride 0, updated once a step: ``Learners.distinct``), every
  robot's row side by side, so the decisions and updates at ``s`` touch a few adjacent cache
  lines (4 for CQL on the maze, 2 for the baselines): ``q[s, r, a]`` (float64), ``n_sa[s, r, a]``
  and ``n_s[s, r]`` (int32, int64 when a call could overflow that) and, for CQL, the history
  ring ``hist[s, r] = [start, length, entries...]`` (the narrowest int holding the joint
  actions), entry ``i`` (0 = oldest) at ``2 + (start + i) % m``; every robot ``r`` reads only
  its own ``[s, r]`` rows, its stream buffer and Generator ``rngs[r]``;
- the env reads its own Generator and buffer, and 16-byte outcome records (see
  `state.env_tables`): ``head`` holds each (state, joint action)'s first outcome, the likeliest
  (>= 0.81 on the maze), the rows of all of a state's joint actions adjacent; ``outcomes`` the
  full rows, read only when the draw falls past the first; on games of more than
  `topo_nav_env.core.MEMO_ROWS` (state, joint action) rows, where the Python env steps from
  the robots' own motion rows, the kernel does too (``Env.factored``, `_motion_step`: the same
  hierarchical pick, margin fallback to the joint row and reward rule, no model needed);
- the loop is bound by memory latency (the tables are larger than L2), so it asks for the next
  state's record, head rows and optimal-action row as soon as that state is known
  (`_prefetch`, a hint that never changes a result), and, before the joint action is known,
  for the records of its likely next states (``Hyper.speculate``, chosen per algorithm by
  measurement in `state.SPECULATE`);
- a stream buffer holds ``pos[r, 1]`` draws of which ``pos[r, 0]`` are read; it is refilled
  with the next `Streams.block` draws of the robot's Generator (``rng.random()`` one at a time,
  the same values as ``rng.random(block)``) exactly when the Python `UniformStream` would be;
- schedules at visit counts below ``schedules.shape[1]`` are looked up in tables the schedule
  objects computed (see `state.schedule_tables`), larger counts use the same ``pow`` expression;
- experience replay (`_replay`): each robot's ring of its last transitions, ``ring.<field>[r,
  slot]`` (one array per field) and ``counters[r] = [added, draws]``, replayed in the Weyl
  order of `cql_agents.replay` (no random draws), so the replayed updates repeat the Python ones
  exactly; the order being known ahead, it requests the next step's replayed records and the
  ring entries of the step after (CQL on the maze, CPU steps/s: 585-617k against 450k without,
  busy machine);
- the functions a step runs (`_decide_team`, `_decide`, `_biased_play`, `_env_advance`,
  `_observe`, `_learn`, `_replay`, ...) are inlined by numba itself (``inline="always"``, at the
  Numba IR level, before LLVM): measured on the maze, CQL +30% CPU steps/s, IndependentQ +50%,
  CentralQ +60%, compiling ~1 s longer; `_replay` as a call (its named tuples flattened into
  ~200 arguments) was 10-15% slower. Small helpers (`_take`, `_env_uniform`, `_greedy`, ...)
  take the arrays they touch, not the named tuples, and are left to LLVM to inline: every
  numba-level inline site adds compile time;
- with ``Belief.on``, `BeliefStateWrapper`'s sensor and exact filter run after every env step
  and reset (`_belief_step`, `_belief_reset`): the sensor's own Generator and 1024-draw buffer,
  the factored filter's per-robot blocks with the products added in the wrapper's order, the
  joint (sparse) fallback on preallocated support arrays (entries merged in input order through
  a state-indexed slot table, then sorted), and an error flag where the wrapper would restart a
  belief of zero likelihood. The learners key on the most likely state (``key``), the env and
  the optimal-action counter on the true state (``s``); on a bare world ``key`` is ``s`` and no
  belief code runs (measured: no loss on the bare maze);
- `evaluate` runs Monte-Carlo episodes of `predict` (`_decide` with ``explore=False``);
- every function is compiled with ``_nrt=False``: no reference counting in the loop (it was a
  third of the run time), so nothing here allocates; the caller passes the scratch arrays.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

from cql_agents.replay import MASK as WEYL_MASK
from cql_agents.replay import WEYL

# algorithms (the learner classes of cql_agents.learners)
CQL, JOINT_ACTION_Q, CENTRAL_Q, INDEPENDENT_Q, DISTRIBUTED_Q, HYSTERETIC_Q = range(6)
# Hyper.speculate: which next states' records to request before the joint action is known
SPECULATE_NONE, SPECULATE_LAST, SPECULATE_ALL = 0, 1, 2
# Env.ints: uniform buffer read / held, joint state, step counter, last collision, just reset
E_POS, E_LEN, E_STATE, E_CYCLES, E_COLLISION, E_RESET = 0, 1, 2, 3, 4, 5
# rows of Motion.work: the robots' poses and nodes, their next poses and nodes, their actions
W_POSE, W_NODE, W_NEXT_POSE, W_NEXT_NODE, W_ACTION = 0, 1, 2, 3, 4
NUM_WORK = 5
# Progress.acc (interval and total counters) and the columns of Progress.irows ...
A_STEPS, A_DECISIONS, A_COORDINATED, A_OPTIMAL, A_COLLISIONS, A_EPISODES = 0, 1, 2, 3, 4, 5
A_TOTAL_EPISODES, A_TIMESTEPS = 6, 7
NUM_ACC = 8
# ... Progress.facc (interval returns, current episode's, all steps') and Progress.frows's
G_RETURNS, G_EPISODE_RETURN, G_CUMULATIVE = 0, 1, 2
NUM_FACC = 3
# BeliefState.ints: sensor buffer read / held, joint mode, support size, MLS, error flag
B_POS, B_LEN, B_JOINT, B_COUNT, B_MLS, B_ERROR = 0, 1, 2, 3, 4, 5
NUM_BINTS = 6
# bits of an outcome's flags (see state.env_tables)
F_COLLISION, F_TERMINAL = 1, 2
HASH_MULTIPLIER = -7046029254386353131  # 0x9E3779B97F4A7C15 as an int64: Fibonacci hashing
PREFETCH_LINES = 8  # at most this many cache lines of one table a step
# rows of Hyper.schedules: value at visit count n, computed by Python (see state.py)
S_EXPLORE, S_TEMPERATURE, S_STEP, S_EPSILON = 0, 1, 2, 3


# ---------------------------------------------------------------------- the kernel's arguments
class Hyper(NamedTuple):
    """The learners' hyperparameters (`state.hyperparameters`) and schedule tables."""

    algo: int  # CQL, ..., HYSTERETIC_Q: the learner class
    gamma: float
    explore_start: float  # PowerDecay of the exploration probability
    explore_scale: float
    explore_power: float
    temperature_start: float  # PowerDecay of the Boltzmann temperature
    temperature_scale: float
    temperature_power: float
    omega: float  # StepSize: n ** -omega, or `alpha` when `constant_step`
    constant_step: bool
    alpha: float
    beta: float  # HystereticQ's step of negative updates
    epsilon_global: bool  # CQL's Epsilon: c * n ** -p, n the global or the state's minimum
    epsilon_c: float
    epsilon_p: float
    k: int  # CQL's sample size and history length (0 for the baselines)
    m: int
    tie_value: bool  # CQL's tie_break == "value"
    replay: int  # replayed transitions per update (0: none)
    neumaier: bool  # Python's sum is Neumaier-compensated (3.12+)
    speculate: int  # SPECULATE_*
    schedules: np.ndarray  # (4, n) float64: the S_* schedules at visit counts 0..n-1


class Outcomes(NamedTuple):
    """Outcome records (`state.env_tables`) viewed as four arrays, per row ``s * J + a``
    (the head: its first outcome) or per (row, outcome)."""

    cdf: np.ndarray
    next_state: np.ndarray
    reward: np.ndarray  # index into EnvTables.rewards
    flags: np.ndarray  # F_COLLISION | F_TERMINAL


class EnvTables(NamedTuple):
    """The model as `TeamNavEnv.step` and `reset` read it (`state.env_tables`)."""

    head: Outcomes
    outcomes: Outcomes
    rewards: np.ndarray  # the distinct rewards, sorted
    initial: np.ndarray  # the cdf of the initial state


class Motion(NamedTuple):
    """The robots' motion and the reward rule as `TeamNavEnv.step` reads them without the joint
    model (`state.motion_tables`, from the world's `dynamics`): per robot r, pose p, action a
    and outcome o (those of positive probability, in the motion table's order) the cdf, the
    outcome's interval ``[low, low + width)`` of [0, 1) and next pose and node."""

    scan: np.ndarray  # [r, p, a, o]: the cdf with the row's last outcome at +inf, so a scan for
    # the first ``scan > v`` stops at an outcome even for a rescaled draw rounded up to 1
    prob: np.ndarray  # [r, p, a, o]: the outcome's probability (the joint row's factors)
    low: np.ndarray  # [r, p, a, o]
    width: np.ndarray  # [r, p, a, o]
    next_pose: np.ndarray  # [r, p, a, o]
    next_node: np.ndarray  # [r, p, a, o]
    num_outcomes: np.ndarray  # [r, p, a]: the row's outcomes
    pose_node: np.ndarray  # [r, p]
    pose_counts: np.ndarray  # [r]
    strides: np.ndarray  # [r]: robot r's pose's share of the joint state (robot 0 most significant)
    goals: np.ndarray  # [r]: goal nodes
    swap: bool  # robots crossing one edge in opposite directions collide
    code_rewards: np.ndarray  # [collision + 2 * goal]: the step's reward
    margin: float  # draws this close to an interval's end take the joint row (`joint_outcomes`)
    snap: float  # `topo_nav_env.model.CDF_SNAP`: the joint row's running sums from it are 1
    start: int  # the start state of `reset`
    work: np.ndarray  # int64 [W_*, r] scratch: poses and nodes now, next ones, actions


class Env(NamedTuple):
    """The world: its model's tables or its robots' motion, its simulator state and settings."""

    factored: bool  # stepped from `motion` (`tables` a stub), else from the model's `tables`
    tables: EnvTables
    motion: Motion  # a 1-robot stub when not `factored`
    rng: np.random.Generator
    buf: np.ndarray  # the uniform buffer (`TeamNavEnv._uniform`)
    ints: np.ndarray  # int64, E_*
    block: int  # the buffer's refill size
    max_cycles: int
    num_joint: int  # joint actions


class BeliefTables(NamedTuple):
    """`BeliefStateWrapper.filter_tables()` (these names) and the model's next states and
    probabilities, which the joint filter predicts through (`state.belief_tables`)."""

    blocks: np.ndarray
    block_ptr: np.ndarray
    block_reading: np.ndarray
    block_row: np.ndarray
    block_base: np.ndarray
    allowed: np.ndarray
    allowed_count: np.ndarray
    likelihood: np.ndarray
    near_terminal: np.ndarray
    marginals: np.ndarray
    neighbours: np.ndarray
    neighbour_count: np.ndarray
    terminal: np.ndarray
    initial_states: np.ndarray
    initial_probs: np.ndarray
    pose_strides: np.ndarray
    pose_counts: np.ndarray
    action_strides: np.ndarray
    action_counts: np.ndarray
    next_states: np.ndarray
    next_probs: np.ndarray


class BeliefState(NamedTuple):
    """The wrapper's `get_sim_state()` and the filter's scratch (`state.belief_state`)."""

    buffer: np.ndarray  # the sensor's uniforms
    ints: np.ndarray  # int64, B_*
    vals: np.ndarray  # the factored belief (robot, depth) and its totals
    sums: np.ndarray
    readings: np.ndarray  # (2, robot): current, new
    states: np.ndarray  # the joint support and its probabilities
    probs: np.ndarray
    post: np.ndarray  # scratch
    rows: np.ndarray
    digits: np.ndarray
    entry_states: np.ndarray
    entry_weights: np.ndarray
    slot: np.ndarray


class Belief(NamedTuple):
    """The belief wrapper's sensor and filter (`state.belief_arrays`; stubs when not `on`)."""

    on: bool
    factored: bool  # the filter starts factored
    noise: float
    block: int  # the sensor buffer's refill size
    tables: BeliefTables
    rng: np.random.Generator
    state: BeliefState


class Streams(NamedTuple):
    """The robots' random streams (`state.stream_arrays`): Generators and unread draws."""

    rngs: tuple  # one np.random.Generator a robot
    buf: np.ndarray  # robot r's draws buf[r, pos[r, 0]:pos[r, 1]], room for a refill
    pos: np.ndarray
    block: int  # `UniformStream`'s refill size


class Ring(NamedTuple):
    """The replay rings, ``[robot, slot]`` (`cql_agents.replay.COLUMNS`)."""

    s: np.ndarray
    joint: np.ndarray
    reward: np.ndarray
    s2: np.ndarray
    terminated: np.ndarray


class Keys(NamedTuple):
    """Sparse tables (``TabularTeam(tables="sparse")``): the learners' rows are numbered in order
    of first sight of their joint state, as the adapter's hashed keys number them; ``on`` False
    (dense tables): the row is the joint state itself."""

    on: bool
    slots: np.ndarray  # int64 [2 ** b]: 1 + the row whose state hashes there (0: empty)
    states: np.ndarray  # int64 [capacity]: each row's joint state
    held: np.ndarray  # int64 [1]: rows held
    q_init: float  # a new row's Q-values


class Learners(NamedTuple):
    """The learners' tables (`state.CompiledTables`): per-state records and per-robot arrays."""

    q: np.ndarray  # [s, r, a]
    n_sa: np.ndarray  # [s, r, a]
    n_s: np.ndarray  # [s, r]
    hist: np.ndarray  # [s, r, 2 + m]: CQL's history rings
    policy: np.ndarray  # [s, r]: DistributedQ's policy (-1: none yet)
    gmin: np.ndarray  # [r] = (global minimum of n_sa, entries at it): CQL's global epsilon
    explored: np.ndarray  # [r]: the last decision explored
    ring: Ring
    counters: np.ndarray  # [r] = (added, replayed)
    keys: Keys
    distinct: int  # tables: 1 when the robots share one (a robot axis of stride 0), else robots


class Layout(NamedTuple):
    """How the robots' columns map joint actions (`TabularLearner.own`, `rest`, ...)."""

    own: np.ndarray  # [r, a]: robot r's own action in joint action a
    rest: np.ndarray  # [r, a]: the others' part of a
    stride: np.ndarray  # [r]: robot r's stride in the joint action
    num_own: np.ndarray  # [r]: its own actions
    width: np.ndarray  # [r]: its table's columns
    team_strides: np.ndarray  # [r]: the team's joint action = sum of actions[r] * strides[r]


class Progress(NamedTuple):
    """`TabularTeam.learn`'s counters and the rows logged at every `log_interval` steps."""

    acc: np.ndarray  # int64, A_*
    facc: np.ndarray  # float64, G_*
    irows: np.ndarray  # [row, A_*]
    frows: np.ndarray  # [row, G_*]
    optimal: np.ndarray  # [s, joint]: the optimal-action mask
    has_optimal: bool
    log_interval: int
    stop_at_log: bool  # end the call at a logged row (the caller runs its callback)


class Scratch(NamedTuple):
    """Scratch arrays (`state.scratch`; the kernel cannot allocate)."""

    vals: np.ndarray
    weights: np.ndarray
    best: np.ndarray
    positions: np.ndarray
    sample: np.ndarray
    actions: np.ndarray  # [r]: the robots' chosen actions


# ---------------------------------------------------------------------- helpers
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
def _prefetch_record(q, s):
    """Prefetch state `s`'s record (every robot's row)."""
    width_bytes = q.strides[0]
    _prefetch_range(q, np.int64(s) * width_bytes, width_bytes)


@njit(cache=True, _nrt=False)
def _take(r, buf, pos):
    """The next buffered draw of robot r's stream, or -1.0 when the buffer is used up.

    Helpers never touch a Generator: they return -1 when a draw is missing, and the caller
    refills the buffer exactly then (`_refill`), at the draw where `UniformStream` would, and
    repeats the decision from its start (decisions only read the tables, so the repeat reads
    the same draws).
    """
    i = pos[r, 0]
    if i == pos[r, 1]:
        return -1.0
    pos[r, 0] = i + 1
    return buf[r, i]


@njit(cache=True, _nrt=False)
def _refill(r, streams, saved):
    """Robot r's stream ran dry at a draw: keep the draws read since `saved` (the decision
    restarts there) and append the next block, as `UniformStream` refills at that very draw."""
    buf, pos, block, rng = streams.buf, streams.pos, streams.block, streams.rngs[r]
    keep = pos[r, 1] - saved
    for j in range(keep):
        buf[r, j] = buf[r, saved + j]
    for j in range(keep, keep + block):  # rng.random(block), one draw at a time
        buf[r, j] = rng.random()
    pos[r, 0] = 0
    pos[r, 1] = keep + block
    return 0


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


# ---------------------------------------------------------------------- the env
@njit(cache=True, _nrt=False)
def _buffered_uniform(rng, buf, ints, pos, length, block):
    """The next buffered draw (``ints[pos]`` the next index, ``ints[length]`` the filled size),
    refilled with ``rng.random(block)`` (one draw at a time, the same values) when used up: the
    env's `TeamNavEnv._uniform` and the sensor's buffer alike."""
    i = ints[pos]
    if i == ints[length]:
        for j in range(block):
            buf[j] = rng.random()
        ints[length] = block
        i = 0
    ints[pos] = i + 1
    return buf[i]


@njit(cache=True, _nrt=False)
def _env_uniform(rng, buf, ints, block):
    """`TeamNavEnv._uniform`: the env's next buffered draw."""
    return _buffered_uniform(rng, buf, ints, E_POS, E_LEN, block)


@njit(cache=True, _nrt=False, inline="always")
def _env_step(s, joint, env):
    """`TeamNavEnv.step`'s outcome of `joint` in `s`: (next state, flags, reward)."""
    if env.factored:
        return _motion_step(s, joint, env.motion, env.rng, env.buf, env.ints, env.block)
    head, rewards = env.tables.head, env.tables.rewards
    row = s * env.num_joint + joint
    u = _env_uniform(env.rng, env.buf, env.ints, env.block)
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
    u = _env_uniform(rng, buf, ints, block)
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


@njit(cache=True, _nrt=False, inline="always")
def _env_advance(s, joint, env, belief):
    """`TeamNavEnv.step` of `joint` in `s`, then the belief wrapper's sensing and filtering:
    ``(s2, key2, collision, terminated, reward, ok)``, ``key2`` the learners' next state (the
    filter's most likely state with a belief, else `s2`). ``ok`` is False after a filter
    error, and the env's integer state is then left as it was."""
    s2, flags, reward = _env_step(s, joint, env)
    collision = (flags & F_COLLISION) != 0
    terminated = (flags & F_TERMINAL) != 0
    key2 = s2
    if belief.on:
        _belief_step(s2, joint, terminated, belief)
        if belief.state.ints[B_ERROR] != 0:
            return s2, key2, collision, terminated, reward, False
        key2 = belief.state.ints[B_MLS]
    ints = env.ints
    ints[E_STATE] = s2
    ints[E_CYCLES] += 1
    ints[E_COLLISION] = 1 if collision else 0
    ints[E_RESET] = 0
    return s2, key2, collision, terminated, reward, True


@njit(cache=True, _nrt=False, inline="always")
def _env_reset(env, belief):
    """`TeamNavEnv.reset` (no seed) and the belief wrapper's reset after it (which may set the
    filter's error flag)."""
    u = _env_uniform(env.rng, env.buf, env.ints, env.block)
    s = np.int64(env.motion.start) if env.factored else _bisect_right(env.tables.initial, u)
    ints = env.ints
    ints[E_STATE], ints[E_CYCLES], ints[E_COLLISION], ints[E_RESET] = s, 0, 0, 1
    if belief.on:
        _belief_reset(s, belief)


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
def _row(state, keys):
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
def _numbered(state, hyper, learners, layout):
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
    u = _take(r, buf, pos)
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
    u = _take(r, buf, pos)
    if u < 0.0:
        return -1
    target = u * _python_sum(weights, n, neumaier)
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
    u = _take(r, buf, pos)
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
        u = _take(r, buf, pos)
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
    u = _take(r, buf, pos)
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
        u = _take(r, buf, pos)
        if u < 0.0:
            return -1, False
        return np.int64(u * layout.num_own[r]), False
    visits = learners.n_s[s, r]
    boltz = False
    if explore:
        u = _take(r, buf, pos)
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
def _decide_team(s, key, explore, speculate, hyper, env, learners, layout, streams, scratch):
    """Every robot's `_decide` at learner state `key` (env state `s`), refilling a robot's
    stream when it runs dry, into ``scratch.actions`` and ``learners.explored``: the joint
    action. `speculate` (SPECULATE_*): which likely next states' records to request early."""
    q, actions, strides = learners.q, scratch.actions, layout.team_strides
    head_next, num_joint = env.tables.head.next_state, env.num_joint
    num_robots = q.shape[1]
    if speculate == SPECULATE_ALL:  # the likely next state of every joint action
        for j in range(num_joint):
            _prefetch_record(q, head_next[s * num_joint + j])
    for r in range(num_robots):
        saved = streams.pos[r, 0]
        while True:
            action, explored = _decide(r, key, explore, hyper, learners, layout, streams, scratch)
            if action >= 0:
                break
            saved = _refill(r, streams, saved)
        actions[r] = action
        learners.explored[r] = explored
        if speculate == SPECULATE_LAST and r == num_robots - 2:
            # all but the last robot have chosen: the likely next state of each joint action
            # still possible, requested while the last robot decides
            partial = s * num_joint
            for x in range(r + 1):
                partial += actions[x] * strides[x]
            for b in range(layout.num_own[r + 1]):
                _prefetch_record(q, head_next[partial + b * strides[r + 1]])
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
        _prefetch_record(q, b_s[r, i])
        _prefetch_record(q, b_s2[r, i])
    size = np.uint64(min(added + 3, capacity))
    for d in range(draws + 2 * replay, draws + 3 * replay):
        at = r * capacity + _weyl_slot(d, size)
        _prefetch(b_s, at * b_s.itemsize)
        _prefetch(b_s2, at * b_s2.itemsize)
        _prefetch(b_joint, at * b_joint.itemsize)
        _prefetch(b_reward, at * b_reward.itemsize)
        _prefetch(b_term, at * b_term.itemsize)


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
            saved = _refill(r, streams, saved)
        policy[s, r] = choice


@njit(cache=True, _nrt=False, inline="always")
def _observe(r, s, joint, reward, s2, terminated, hyper, learners, layout, streams, scratch):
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


# ---------------------------------------------------------------------- the belief wrapper
# `BeliefStateWrapper`'s sensor and exact filter (`topo_nav_env.wrappers.belief`), repeated
# operation for operation, on a `Belief`: its constant tables `tab` (`BeliefTables`, from the
# wrapper's `filter_tables()`) and its state `bel` (`BeliefState`, from `get_sim_state()`).


@njit(cache=True, _nrt=False)
def _sensor_uniform(rng, buf, ibel, block):
    """The wrapper's next sensor uniform: its buffer refilled with ``rng.random(block)``."""
    return _buffered_uniform(rng, buf, ibel, B_POS, B_LEN, block)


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
def _belief_step(s2, joint, terminated, belief):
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
def _belief_reset(s, belief):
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


# ---------------------------------------------------------------------- the loops
@njit(cache=True, _nrt=False)
def run(n_steps, hyper, env, belief, streams, learners, layout, progress, scratch):
    """Up to `n_steps` steps of `TabularTeam.learn`; returns (steps done, rows written).

    A row is written whenever the step count reaches a multiple of the logging interval; with
    ``progress.stop_at_log`` the chunk ends there (the caller runs its callback).

    ``s`` is the base env's true state (it steps the env and indexes the optimal-action mask),
    ``key`` the learners' state: ``s`` itself, or with ``belief.on`` the most likely state of
    the belief wrapper's filter, which runs after every env step and reset. A filter error (a
    reading of zero likelihood) ends the call at that step, before its updates, with
    ``belief.state.ints[B_ERROR]`` set.
    """
    acc, facc, optimal = progress.acc, progress.facc, progress.optimal
    q, ints, bints, keys = learners.q, env.ints, belief.state.ints, learners.keys
    head_cdf, num_joint = env.tables.head.cdf, env.num_joint
    num_robots = q.shape[1]
    rows = 0
    done = 0
    s = ints[E_STATE]
    # (a state is numbered when observed: a caller's reset() just before leaves it to us)
    key = bints[B_MLS] if belief.on else _numbered(s, hyper, learners, layout)
    while done < n_steps:
        if keys.on and keys.held[0] + 2 > keys.states.shape[0]:
            break  # a step numbers at most two states (the next and a reset's): grow first
        joint = _decide_team(
            s, key, True, hyper.speculate, hyper, env, learners, layout, streams, scratch
        )
        acc[A_DECISIONS] += num_robots
        for r in range(num_robots):
            if not learners.explored[r]:
                acc[A_COORDINATED] += 1
        s2, key2, collision, terminated, reward, ok = _env_advance(s, joint, env, belief)
        if not ok:
            ints[E_STATE] = s2
            break
        key2 = _numbered(key2, hyper, learners, layout)
        # what the next step reads, requested now: key2's record, s2's first outcomes and
        # optimal row
        _prefetch_record(q, key2)
        if not env.factored:
            _prefetch_range(
                head_cdf, s2 * num_joint * head_cdf.strides[0], num_joint * head_cdf.strides[0]
            )
        if progress.has_optimal:
            _prefetch_range(optimal, s2 * num_joint, num_joint)
        truncated = (not terminated) and ints[E_CYCLES] >= env.max_cycles
        if progress.has_optimal and optimal[s, joint]:
            acc[A_OPTIMAL] += 1
        for r in range(learners.distinct):  # (one update of a shared table)
            _observe(
                r, key, joint, reward, key2, terminated, hyper, learners, layout, streams, scratch
            )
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
            _env_reset(env, belief)
            s2 = ints[E_STATE]
            key2 = bints[B_MLS] if belief.on else _numbered(s2, hyper, learners, layout)
        s, key = s2, key2
        if acc[A_TIMESTEPS] % progress.log_interval == 0:
            for i in range(NUM_ACC):
                progress.irows[rows, i] = acc[i]
            for i in range(NUM_FACC):
                progress.frows[rows, i] = facc[i]
            rows += 1
            for i in range(A_TOTAL_EPISODES):
                acc[i] = 0
            facc[G_RETURNS] = 0.0
            if progress.stop_at_log:
                break
    return done, rows


@njit(cache=True, _nrt=False)
def evaluate(episodes, hyper, env, belief, streams, learners, layout, scratch, returns, counts):
    """`episodes` episodes of `TabularTeam.predict` (`state.evaluate_compiled`): exploration
    off, the predict streams in `streams`, the tables only read. The first episode starts from
    the env's current state (just reset), the others from a reset. Episode e writes
    ``returns[e] = (discounted return at hyper.gamma, return)`` and ``counts[e] = (terminated,
    steps with a collision, length)``. Returns the episodes done (fewer after a filter error,
    see `run`)."""
    ints, bints = env.ints, belief.state.ints
    for e in range(episodes):
        if e > 0:
            _env_reset(env, belief)
            if belief.on and bints[B_ERROR] != 0:
                return e
        total, discounted, discount = 0.0, 0.0, 1.0
        collisions, length, terminated = 0, 0, False
        while True:
            s = ints[E_STATE]
            key = bints[B_MLS] if belief.on else _row(s, learners.keys)
            joint = _decide_team(
                s, key, False, SPECULATE_NONE, hyper, env, learners, layout, streams, scratch
            )
            _, _, collision, terminated, reward, ok = _env_advance(s, joint, env, belief)
            if not ok:
                return e
            total += reward
            discounted += discount * reward
            discount *= hyper.gamma
            collisions += 1 if collision else 0
            length += 1
            if terminated or ints[E_CYCLES] >= env.max_cycles:
                break
        returns[e, 0], returns[e, 1] = discounted, total
        counts[e, 0], counts[e, 1], counts[e, 2] = 1 if terminated else 0, collisions, length
    return episodes


@njit(cache=True, _nrt=False)
def decide(state, explore, insert, hyper, env, learners, layout, streams, scratch):
    """One decision of the team at learner state `state` (`state.CompiledTables.decide`):
    `TabularTeam.act` (`explore` and `insert`: a state first seen gets a row) or `predict`
    (not `insert`: a state the tables do not hold plays `unseen_action`). Returns the joint
    action (CentralQ: its controller's), the robots' own actions in ``scratch.actions``."""
    key = _numbered(state, hyper, learners, layout) if insert else _row(state, learners.keys)
    return _decide_team(
        state, key, explore, SPECULATE_NONE, hyper, env, learners, layout, streams, scratch
    )


@njit(cache=True, _nrt=False)
def update(state, joint, rewards, next_state, ended, hyper, learners, layout, streams, scratch):
    """`TabularTeam.observe` of one transition (`state.CompiledTables.update`): both states
    numbered when first seen, then table r's `_observe` with ``rewards[r]`` and ``ended[r]``
    (one update of a shared table). The caller leaves room for two rows."""
    key = _numbered(state, hyper, learners, layout)
    key2 = _numbered(next_state, hyper, learners, layout)
    for r in range(learners.distinct):
        _observe(
            r, key, joint, rewards[r], key2, ended[r], hyper, learners, layout, streams, scratch
        )
