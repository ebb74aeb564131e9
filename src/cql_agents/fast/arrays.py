"""The numba kernels' arguments and shared helpers (`cql_agents.fast`): the named tuples
(numba passes them as structs; `state.py` packs them), their index constants, and the helpers
every twin uses: prefetch hints, the robots' buffered streams, Python's float sum."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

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
    """`belief_tables.filter_tables` (these names) and the model's next states and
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
def prefetch(typingctx, array, offset):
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
def prefetch_range(array, start, size):
    """Prefetch the lines holding bytes ``start .. start + size - 1`` of `array`'s data (those
    of the first ``64 * PREFETCH_LINES`` bytes when there are more)."""
    size = min(size, 64 * PREFETCH_LINES)
    for offset in range(start, start + size, 64):
        prefetch(array, offset)
    prefetch(array, start + size - 1)


@njit(cache=True, _nrt=False)
def prefetch_record(q, s):
    """Prefetch state `s`'s record (every robot's row)."""
    width_bytes = q.strides[0]
    prefetch_range(q, np.int64(s) * width_bytes, width_bytes)


@njit(cache=True, _nrt=False)
def take(r, buf, pos):
    """The next buffered draw of robot r's stream, or -1.0 when the buffer is used up.

    Helpers never touch a Generator: they return -1 when a draw is missing, and the caller
    refills the buffer exactly then (`refill`), at the draw where `UniformStream` would, and
    repeats the decision from its start (decisions only read the tables, so the repeat reads
    the same draws).
    """
    i = pos[r, 0]
    if i == pos[r, 1]:
        return -1.0
    pos[r, 0] = i + 1
    return buf[r, i]


@njit(cache=True, _nrt=False)
def refill(r, streams, saved):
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
def bisect_right(a, x):
    lo, hi = 0, a.shape[0]
    while lo < hi:
        mid = (lo + hi) // 2
        if x < a[mid]:
            hi = mid
        else:
            lo = mid + 1
    return lo


@njit(cache=True, _nrt=False)
def python_sum(values, n, neumaier):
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
def buffered_uniform(rng, buf, ints, pos, length, block):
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
