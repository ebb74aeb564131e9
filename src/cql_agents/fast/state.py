"""`learn_compiled`: a `TabularTeam`'s learners and env as arrays, the kernel, and back;
`evaluate_compiled`: Monte-Carlo episodes of its `predict` policy the same way.

The conversion goes through the learners' public state: `tables()`/`load_tables()` (what `save`
and `load` use) and `UniformStream.get_state()`/`set_state()`; the env's state is its Generator
``np_random``, the unread rest of its uniform buffer, the joint state and the step counter. A
belief wrapper (`BeliefStateWrapper(world, output="mls")`) adds its constant tables
(`cql_agents.fast.belief_tables.filter_tables`, see `belief_tables`) and its sensor and filter
state (`get_sim_state()` / `set_sim_state()`, see `belief_state`): its Generator is read by the
kernel in place. The
team keeps the kernel's arrays between calls (``team.compiled``, a `CompiledTables`): learning
in chunks grows them in place (rows and replay slots are allocated up front, lent page by page),
`predict`, `act` and `observe` run the kernel's single decisions and updates on them
(`loop.decide`, `loop.update`), `evaluate_compiled` and `save` read them as they are; only
reading ``team.learners`` (within the table budget) loads them into the Python tables, so that
the Python backend continues from exactly where the kernel stopped. The arrays are laid out for the kernel (one record per
state, see `state_records`; the dense model's outcome records, `env_tables`, or the robots'
motion rows, `motion_tables`); sparse tables number their states in a hash table (`kernel.Keys`),
with rows for every state ``max_states`` allows within the budget (lent page by page); CQL's and JointActionQ's robots, whose joint-action rows get the same
updates, share one table while their tables are equal (`_shared`). The cyclic garbage collector
is paused while tables are converted (`_gc_paused`: the tens of thousands of small lists made
no garbage, but collecting them cost more than the conversion itself).

Exact equivalence with the Python loop holds because both read every random stream (one per robot,
one for the env, one for the sensor) in the same order and refill it in the same blocks from the
same Generator, and the kernel repeats the Python float operations in the same order (Python's
``sum`` of the Boltzmann weights included: plain on 3.11, Neumaier-compensated on 3.12+; the
filter's sums have an order fixed by the wrapper itself).
"""

from __future__ import annotations

import contextlib
import functools
import gc
import sys
import time
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from cql_agents import learners as L
from cql_agents.fast import arrays as kernel
from cql_agents.fast import learner_kernel, loop
from cql_agents.fast.belief_tables import filter_tables
from cql_agents.metrics import IntervalStats
from cql_agents.progress import ProgressLine
from cql_agents.replay import COLUMNS, DTYPES
from cql_agents.schedules import Epsilon, PowerDecay, StepSize
from cql_agents.streams import BLOCK
from topo_nav_env.core import MEMO_ROWS
from topo_nav_env.core import UNIFORM_BLOCK as ENV_BLOCK
from topo_nav_env.model import CDF_SNAP

ALGORITHM_CODES: dict[type, int] = {
    L.CoordinatedQLearner: kernel.CQL,
    L.JointActionQLearner: kernel.JOINT_ACTION_Q,
    L.CentralQLearner: kernel.CENTRAL_Q,
    L.IndependentQLearner: kernel.INDEPENDENT_Q,
    L.DistributedQLearner: kernel.DISTRIBUTED_Q,
    L.HystereticQLearner: kernel.HYSTERETIC_Q,
}
PROGRESS_CHUNK = 1 << 20  # steps per kernel call when only the progress bar needs Python
SCHEDULE_SIZE = 4096  # visit counts whose schedule values the kernel looks up instead of pow
# which likely next states the kernel requests early, measured on the maze (CPU steps/s, before
# the decisions were inlined; not re-measured since): CQL
# after the first robot's choice +8% (every joint action's instead: -7%); CentralQ every joint
# action's +15%; IndependentQ none (after the first robot's choice: +-0, every one's: -30%)
SPECULATE = {kernel.CQL: kernel.SPECULATE_LAST, kernel.CENTRAL_Q: kernel.SPECULATE_ALL}
RECORD_ALIGN = 64  # bytes: state records start on a cache line
COPY_ROWS = 1 << 16  # rows copied at a time when the kept tables grow (bounded temporaries)


@functools.lru_cache(maxsize=16)
def schedule_tables(explore, temperature, step, epsilon) -> np.ndarray:
    """The schedules at visit counts ``0..SCHEDULE_SIZE-1``, computed by the schedule objects
    themselves (so equal to the Python path by construction); larger counts use ``pow``."""
    counts = range(SCHEDULE_SIZE)
    tables = np.zeros((4, SCHEDULE_SIZE))
    tables[kernel.S_EXPLORE] = [explore(n) for n in counts]
    tables[kernel.S_TEMPERATURE] = [temperature(n) for n in counts]
    if step.constant is None:
        tables[kernel.S_STEP, 1:] = [step(n) for n in counts[1:]]
    if epsilon is not None:
        tables[kernel.S_EPSILON] = [epsilon(n) for n in counts]
    tables.flags.writeable = False
    return tables


# ---------------------------------------------------------------------- the env
_ENV_TABLES: weakref.WeakKeyDictionary[Any, kernel.EnvTables] = weakref.WeakKeyDictionary()


def env_tables(model) -> kernel.EnvTables:
    """The model as `TeamNavEnv.step` and `reset` read it: ``(head, outcomes, rewards, initial)``.

    Per row ``s * J + a`` the outcomes of positive probability come first (in the model's order)
    as 16-byte records viewed as four arrays: cdf (the last kept one at exactly 1, so a scan for
    the first ``cdf > u`` with ``u < 1`` stops there without a width), next state, index into the
    sorted distinct `rewards`, flags (collision, next state terminal). ``outcomes`` holds the
    rows, ``head`` every row's first outcome in a buffer of its own, so that the first outcomes
    of all of a state's joint actions share a few cache lines; `initial` is the cdf of `reset`.
    """
    cached = _ENV_TABLES.get(model)
    if cached is not None:
        return cached
    num_outcomes = model.num_outcomes
    probs = model.next_probs.reshape(-1, num_outcomes)
    order = np.argsort(probs <= 0, axis=1, kind="stable")

    def take(values: np.ndarray) -> np.ndarray:
        flat = values.reshape(-1, num_outcomes)
        return np.take_along_axis(flat, order, axis=1)

    cdf = take(model.next_cdf).astype(np.float64)
    widths = (probs > 0).sum(axis=1)
    cdf[np.arange(len(widths)), widths - 1] = 1.0
    cdf[np.arange(num_outcomes) >= widths[:, None]] = 2.0  # never read (beyond the last kept)
    next_states = take(model.next_states)
    if next_states.max(initial=0) >= 2**31:
        raise ValueError("backend='numba' needs fewer than 2**31 joint states")
    rewards, index = np.unique(take(model.next_rewards).astype(np.float64), return_inverse=True)
    flags = take(model.next_collisions).astype(np.uint8) * kernel.F_COLLISION
    flags |= np.asarray(model.terminal, dtype=np.uint8)[next_states] * kernel.F_TERMINAL
    wide = len(rewards) > 2**16  # then 24-byte records with a 4-byte index
    values: tuple[np.ndarray, ...] = (cdf, next_states, index.reshape(cdf.shape), flags)
    outcomes = _outcome_views(_aligned((*cdf.shape, 24 if wide else 16)), wide)
    head = _outcome_views(_aligned((len(cdf), 24 if wide else 16)), wide)
    for full, first, value in zip(outcomes, head, values, strict=True):
        full[...] = value
        first[...] = value[:, 0]
    initial = np.cumsum(model.initial).astype(np.float64)
    initial[-1] = 1.0
    cached = kernel.EnvTables(head, outcomes, rewards, initial)
    _ENV_TABLES[model] = cached
    return cached


def motion_tables(world) -> kernel.Motion:
    """A world's motion as the kernel's factored stepper reads it, from `TeamNavEnv.dynamics`
    alone (`topo_nav_env.core.TeamDynamics`): every robot's rows (``robot_rows``: the cdf, the
    intervals ``low, width``, next poses and nodes of the outcomes of positive probability, the
    very floats `step` uses), their probabilities (``positive``, the factors of
    `joint_outcomes`), the goals, the reward rule (`topo_nav_env.rules.TeamRules`: trades
    counted or not, ``code_rewards``) and the margin; fresh scratch. Every robot has the world's
    motion."""
    dynamics = world.dynamics
    probs, rules = dynamics.positive, dynamics.rules
    rows, n = dynamics.robot_rows, len(dynamics.strides)
    num_poses, num_actions = len(rows), len(rows[0])
    depth = max(len(cdf) for row in rows for cdf, _ in row.values())
    motion = _motion_arrays(n, num_poses, num_actions, depth)
    for pose, row in enumerate(rows):
        for action, (cdf, outcomes) in row.items():
            width = len(cdf)
            at = (slice(None), pose, action, slice(0, width))
            motion.scan[at] = [*cdf[:-1], np.inf]
            motion.low[at] = [low for _, _, low, _ in outcomes[:width]]
            motion.width[at] = [size for *_, size in outcomes[:width]]
            motion.next_pose[at] = [target for target, *_ in outcomes[:width]]
            motion.next_node[at] = [node for _, node, *_ in outcomes[:width]]
            motion.prob[at] = probs[pose][action][0]  # in the table's order
            motion.num_outcomes[:, pose, action] = width
    motion.pose_node[:] = dynamics.pose_node
    motion.pose_counts[:] = dynamics.pose_counts
    motion.strides[:] = dynamics.strides
    motion.goals[:] = dynamics.goals
    motion.code_rewards[:] = rules.code_rewards
    return motion._replace(
        swap=rules.swap_collision,
        margin=float(dynamics.margin),
        snap=float(CDF_SNAP),
        start=int(dynamics.start_state),
    )


def _motion_arrays(num_robots: int, num_poses: int, num_actions: int, depth: int) -> kernel.Motion:
    """`kernel.Motion` of these sizes: zero tables (the scan at +inf, widths 1), no swaps."""
    shape = (num_robots, num_poses, num_actions, depth)
    return kernel.Motion(
        scan=np.full(shape, np.inf),
        prob=np.zeros(shape),
        low=np.zeros(shape),
        width=np.ones(shape),
        next_pose=np.zeros(shape, dtype=np.int64),
        next_node=np.zeros(shape, dtype=np.int64),
        num_outcomes=np.ones(shape[:3], dtype=np.int64),
        pose_node=np.zeros(shape[:2], dtype=np.int64),
        pose_counts=np.ones(num_robots, dtype=np.int64),
        strides=np.ones(num_robots, dtype=np.int64),
        goals=np.zeros(num_robots, dtype=np.int64),
        swap=False,
        code_rewards=np.zeros(4),
        margin=0.0,
        snap=1.0,
        start=0,
        work=np.zeros((kernel.NUM_WORK, num_robots), dtype=np.int64),
    )


def _outcome_views(record: np.ndarray, wide: bool) -> kernel.Outcomes:
    """cdf (f8), next state (i4), reward index (u2, or u4 when `wide`) and flags (u1) of
    outcome records (the last axis: 16 or 24 bytes)."""
    return kernel.Outcomes(
        _field(record, 0, np.float64),
        _field(record, 8, np.int32),
        _field(record, 12, np.uint32 if wide else np.uint16),
        _field(record, 16 if wide else 14, np.uint8),
    )


def _aligned(shape: tuple[int, ...]) -> np.ndarray:
    """Zeroed bytes of `shape` starting on a cache line (64 bytes)."""
    size = int(np.prod(shape))
    raw = np.zeros(size + 64, dtype=np.uint8)
    skip = -raw.ctypes.data % 64
    return raw[skip : skip + size].reshape(shape)


def _field(record: np.ndarray, offset: int, dtype, shape: tuple[int, ...] = ()) -> np.ndarray:
    """A view of `dtype` values of `shape` at byte `offset` of every record (the last axis)."""
    count = int(np.prod(shape))
    size = np.dtype(dtype).itemsize * count
    view = record[..., offset : offset + size].view(dtype)
    view = view.reshape(record.shape[:-1] + shape)  # splits the last axis: never a copy
    assert np.shares_memory(view, record)
    return view


# the tables of the stepper an env does not use: one array type either way (one compiled kernel)
_ENV_STUB = kernel.EnvTables(
    head=_outcome_views(_aligned((1, 16)), wide=False),
    outcomes=_outcome_views(_aligned((1, 1, 16)), wide=False),
    rewards=np.zeros(1),
    initial=np.ones(1),
)
_MOTION_STUB = _motion_arrays(1, 1, 1, 1)


def _env_stub(num_joint: int) -> kernel.Env:
    """The env argument of the kernel's single decisions (`CompiledTables.decide`), which
    read no env: the stub tables, in the types of a real one."""
    return kernel.Env(
        factored=True,
        tables=_ENV_STUB,
        motion=_MOTION_STUB,
        rng=np.random.default_rng(0),
        buf=np.zeros(ENV_BLOCK),
        ints=np.zeros(6, dtype=np.int64),
        block=ENV_BLOCK,
        max_cycles=1,
        num_joint=int(num_joint),
    )


def check_env(team) -> tuple[Any, Any]:
    """``(world, wrapper)``: the team's `TeamNavEnv` and its `BeliefStateWrapper` (None when the
    team learns on the bare world), or a clear error naming what the compiled backend needs."""
    from topo_nav_env.core import TeamNavEnv
    from topo_nav_env.wrappers import BeliefStateWrapper

    adapter, env = team.adapter, team.adapter.env
    need = (
        "backend='numba' needs a topo_nav world (env.joint_counts() and env.joint_state, its "
        "per-robot motion and reward rule)"
    )
    if isinstance(env, BeliefStateWrapper):
        world, wrapper = env.env, env
        problems = []
        if env.output != "mls":
            problems.append(f"output={env.output!r} (the learners would key on belief vectors)")
        if not isinstance(world, TeamNavEnv):
            problems.append(f"it wraps a {type(world).__name__}, not a topo_nav world itself")
        if env.filter_noise != env.sensor_noise:
            problems.append(
                f"filter_noise={env.filter_noise} differs from sensor_noise={env.sensor_noise} "
                "(a mis-specified filter meets readings of zero likelihood, whose restart the "
                "compiled filter does not implement)"
            )
        if adapter.sparse:
            problems.append("sparse tables (tables='sparse': use dense tables under the wrapper)")
        elif not getattr(adapter, "key_is_joint_pose", False):
            problems.append(
                f"the learners are keyed by {adapter.keyed_by!r}, not by the joint pose their "
                "robot observes (state_key='observation' or 'joint_observation')"
            )
        if problems:
            raise ValueError(
                "backend='numba' runs the belief wrapper as BeliefStateWrapper(<topo_nav world>, "
                "output='mls') with filter_noise == sensor_noise and learners keyed by the "
                f"observed joint pose; this one has {'; '.join(problems)}; use backend='python'"
            )
    else:
        # (not hasattr(env, "model"): that would build the model)
        missing = [name for name in ("joint_counts", "joint_state") if not hasattr(env, name)]
        if adapter.keyed_by == "state_fn":
            raise ValueError(
                f"{need}: a state_fn replaces the model's state key; use backend='python'"
            )
        if missing:
            why = f"{type(env).__name__} lacks {' and '.join(missing)}"
            raise ValueError(f"{need}: {why}; use backend='python'")
        if not isinstance(env, TeamNavEnv):
            raise ValueError(
                f"{need} and is simulated from its own tables, so it must be the world itself (or "
                f"BeliefStateWrapper(world, output='mls')): {type(env).__name__} wraps or "
                "replaces a TeamNavEnv and may change its observations or randomness; use "
                "backend='python'"
            )
        if adapter.keyed_by != "model":
            raise ValueError(
                f"{need}: its learners are keyed by {adapter.keyed_by!r}, not by the model's "
                "state; use backend='python'"
            )
        world, wrapper = env, None
    if world.render_mode == "human":
        raise ValueError("backend='numba' cannot render while learning; use render_mode=None")
    return world, wrapper


# ---------------------------------------------------------------------- the belief wrapper
# dtype and rank of each of the kernel's belief tables (`kernel.BeliefTables`): the wrapper's
# `filter_tables` of these names, then the model's next states and probabilities
_BELIEF_TABLES = {
    "blocks": (np.float64, 3), "block_ptr": (np.int64, 1), "block_reading": (np.int64, 1),
    "block_row": (np.int64, 1), "block_base": (np.int64, 1), "allowed": (np.int64, 3),
    "allowed_count": (np.int64, 2), "likelihood": (np.float64, 3),
    "near_terminal": (np.uint8, 2), "marginals": (np.float64, 2), "neighbours": (np.int64, 3),
    "neighbour_count": (np.int64, 2), "terminal": (np.uint8, 1),
    "initial_states": (np.int64, 1), "initial_probs": (np.float64, 1),
    "pose_strides": (np.int64, 1), "pose_counts": (np.int64, 1),
    "action_strides": (np.int64, 1), "action_counts": (np.int64, 1),
    "next_states": (np.int64, 3), "next_probs": (np.float64, 3),
}  # fmt: skip
assert tuple(_BELIEF_TABLES) == kernel.BeliefTables._fields
BELIEF_TABLES = kernel.BeliefTables._fields[:-2]  # the names read from `filter_tables`


def _readonly(array: np.ndarray) -> np.ndarray:
    """A read-only C-contiguous view (one array type for numba, so one compiled kernel)."""
    view = np.ascontiguousarray(array).view()
    view.flags.writeable = False
    return view


def belief_tables(wrapper, model) -> kernel.BeliefTables:
    """The kernel's constant belief tables (`BELIEF_TABLES`, then the model's next states and
    probabilities, which the joint filter predicts through); stubs without a wrapper."""
    if wrapper is None:
        return kernel.BeliefTables(
            *(_readonly(np.zeros((1,) * rank, dtype)) for dtype, rank in _BELIEF_TABLES.values())
        )
    tables = filter_tables(wrapper)
    arrays = [tables[name] for name in BELIEF_TABLES]
    arrays += [
        np.asarray(model.next_states, dtype=np.int64),
        np.asarray(model.next_probs, dtype=np.float64),
    ]
    out = kernel.BeliefTables(*(_readonly(a) for a in arrays))
    for a, (dtype, rank) in zip(out, _BELIEF_TABLES.values(), strict=True):
        assert a.dtype == dtype and a.ndim == rank, (a.dtype, a.ndim)
    return out


def belief_state(wrapper, model) -> kernel.BeliefState:
    """The wrapper's `get_sim_state` as the kernel's arrays with scratch sized for the joint
    filter: after a correction its support lies in the product of the readings' allowed pose
    sets, so a prediction makes at most that times `num_outcomes` entries (or the initial
    distribution's support, for a joint filter's reset); stubs without a wrapper."""
    if wrapper is None:
        n = depth = cap = 1
        num_states, block = 1, 1
        state = None
    else:
        tables = filter_tables(wrapper)
        state = wrapper.get_sim_state()
        n, depth = tables["allowed"].shape[0], int(tables["depth"])
        support = int(np.prod(tables["allowed_count"].max(axis=1)))
        held = 0 if state["joint"] is None else len(state["joint"][0])
        initial = len(tables["initial_states"])
        cap = max(support * model.num_outcomes, initial, held, 1)
        num_states, block = model.num_states, int(tables["uniform_block"])
    ints = np.zeros(kernel.NUM_BINTS, dtype=np.int64)
    vals, sums = np.zeros((n, depth)), np.ones(n)
    readings = np.zeros((2, n), dtype=np.int64)
    states, probs = np.zeros(cap, dtype=np.int64), np.zeros(cap)
    rest = [] if state is None else state["uniforms"]
    buffer = np.zeros(max(block, len(rest)))
    buffer[: len(rest)] = rest
    ints[kernel.B_LEN] = len(rest)
    if state is not None:
        readings[:] = state["readings"]
        ints[kernel.B_MLS] = state["mls"]
        if state["joint"] is None:
            vals[:], sums[:] = state["vals"], state["sums"]
        else:
            held_states, held_probs = state["joint"]
            ints[kernel.B_JOINT], ints[kernel.B_COUNT] = 1, len(held_states)
            states[: len(held_states)], probs[: len(held_states)] = held_states, held_probs
    return kernel.BeliefState(
        buffer=buffer,
        ints=ints,
        vals=vals,
        sums=sums,
        readings=readings,
        states=states,
        probs=probs,
        post=np.zeros((n, depth + 1)),
        rows=np.zeros(n, dtype=np.int64),
        digits=np.zeros(n, dtype=np.int64),
        entry_states=np.zeros(cap, dtype=np.int64),
        entry_weights=np.zeros(cap),
        slot=np.full(num_states, -1, dtype=np.int64),
    )


def belief_arrays(wrapper, model) -> kernel.Belief:
    """The kernel's `kernel.Belief` for `wrapper` (stubs, not ``on``, when None)."""
    tab, bel = belief_tables(wrapper, model), belief_state(wrapper, model)
    if wrapper is None:
        return kernel.Belief(False, False, 0.0, 1, tab, np.random.default_rng(0), bel)
    tables = filter_tables(wrapper)
    return kernel.Belief(
        on=True,
        factored=bool(tables["factored"]),
        noise=float(tables["sensor_noise"]),
        block=int(tables["uniform_block"]),
        tables=tab,
        rng=wrapper.sensor_rng,
        state=bel,
    )


def belief_write_back(wrapper, bel: kernel.BeliefState) -> None:
    """The kernel's belief arrays back into the wrapper (`set_sim_state`)."""
    ints, readings = bel.ints, bel.readings
    joint = None
    if ints[kernel.B_JOINT]:
        count = int(ints[kernel.B_COUNT])
        joint = (bel.states[:count].copy(), bel.probs[:count].copy())
    wrapper.set_sim_state(
        {
            "bit_generator": wrapper.sensor_rng.bit_generator.state,
            "uniforms": bel.buffer[ints[kernel.B_POS] : ints[kernel.B_LEN]].tolist(),
            "readings": tuple(readings[0].tolist()),
            "vals": None if joint is not None else bel.vals.copy(),
            "sums": None if joint is not None else bel.sums.tolist(),
            "joint": joint,
            "mls": int(ints[kernel.B_MLS]),
            "warned": wrapper.get_sim_state()["warned"],
        }
    )


# ---------------------------------------------------------------------- the learners
def _schedules(team) -> tuple[PowerDecay, PowerDecay, StepSize]:
    explore, temperature, step = team.explore, team.temperature, team.step_size
    for value, kind in ((explore, PowerDecay), (temperature, PowerDecay), (step, StepSize)):
        if type(value) is not kind:
            raise NotImplementedError(
                f"backend='numba' knows the {kind.__name__} schedule only, got "
                f"{type(value).__name__}; use backend='python'"
            )
    return explore, temperature, step


def _algorithm(team) -> int:
    kind = type(_robots(team)[0])
    code = ALGORITHM_CODES.get(kind)
    if code is None:
        raise NotImplementedError(
            f"backend='numba' implements {', '.join(c.__name__ for c in ALGORITHM_CODES)}; "
            f"{kind.__name__} needs backend='python'"
        )
    return code


def _small_int(largest: int) -> type:
    """The narrowest signed integer type holding ``0..largest``."""
    for kind in (np.int8, np.int16, np.int32):
        if largest <= np.iinfo(kind).max:
            return kind
    return np.int64


def state_records(num_states: int, num_robots: int, width: int, m: int, counts, history):
    """One record per state holding every robot's row: q, n(s, a), n(s) and, for CQL
    (`history` a type), the history ring ``[start, length, entries...]``, so that the
    decisions and updates at a state touch a few adjacent cache lines. Returns the views
    ``q[s, r, a]``, ``n_sa[s, r, a]``, ``n_s[s, r]``, ``hist[s, r, i]`` (a stub without history:
    the kernel then never reads it)."""
    fields = [
        ("q", np.float64, (num_robots, width)),
        ("n_sa", counts, (num_robots, width)),
        ("n_s", counts, (num_robots,)),
    ]
    if history is not None:
        fields.append(("hist", history, (num_robots, m + 2)))
    offsets, size = [], 0
    for _, kind, shape in fields:
        itemsize = np.dtype(kind).itemsize
        size += -size % itemsize
        offsets.append(size)
        size += itemsize * int(np.prod(shape))
    size += -size % RECORD_ALIGN
    record = _aligned((num_states, size))
    views = {
        name: _field(record, offset, kind, shape)
        for (name, kind, shape), offset in zip(fields, offsets, strict=True)
    }
    if history is None:  # the same array type as a real history (one compiled kernel)
        views["hist"] = _field(_aligned((2, 8)), 0, np.int8, (1, 3))
    return views["q"], views["n_sa"], views["n_s"], views["hist"]


def _record_bytes(algo: int, distinct: int, num_robots: int, width: int, m: int, counts) -> int:
    """Bytes a state of the kernel's tables takes: its record (`state_records`) and, for
    DistributedQ, its policy row."""
    history = _small_int(max(m, width - 1)) if algo == kernel.CQL else None
    # (two rows: numpy leaves the stride of an axis of length 1 unspecified)
    record = state_records(2, distinct, width, m, counts, history)[0]
    return record.strides[0] + (8 * num_robots if algo == kernel.DISTRIBUTED_Q else 0)


def state_bytes(team) -> int:
    """Bytes a visited state will take in the kernel's tables of a new `team` (whose robots'
    tables are still equal: CQL's and JointActionQ's are kept once)."""
    algo, robots = _algorithm(team), _robots(team)
    shared = algo in (kernel.CQL, kernel.JOINT_ACTION_Q) and len(robots) > 1
    m = robots[0].m if algo == kernel.CQL else 1
    width = max(robot.width for robot in robots)
    return _record_bytes(algo, 1 if shared else len(robots), len(robots), width, m, np.int32)


def _robots(team) -> list:
    """The team's learner objects, without loading the compiled tables into them (reading
    `TabularTeam.learners` would)."""
    compiled = team.compiled
    return compiled.robots if compiled is not None else team.learners


def _draws_beyond(algo: int, robots: list) -> int:
    """The draws a decision may take beyond a refill (CQL's sample size; 1 otherwise)."""
    return robots[0].k if algo == kernel.CQL else 1


@dataclass
class _Records:
    """Freshly allocated per-state records (`state_records`), DistributedQ's policy rows and
    CQL's global minimum counts, for `distinct` tables of `capacity` rows."""

    q: np.ndarray
    n_sa: np.ndarray
    n_s: np.ndarray
    hist: np.ndarray
    policy: np.ndarray
    gmin: np.ndarray
    capacity: int
    distinct: int

    @classmethod
    def allocate(
        cls, team, algo: int, robots: list, distinct: int, held: int, rows: int, largest: int
    ) -> _Records:
        """Records for `held` states and room for `rows` (sparse tables: for every state
        ``max_states`` allows, within the team's table budget), with counts of the narrowest
        type that holds `largest`."""
        # a count grows by at most one a step: int32 unless it could overflow in this call
        counts = np.int32 if largest < 2**31 else np.int64
        width = max(robot.width for robot in robots)
        m = robots[0].m if algo == kernel.CQL else 1
        history = _small_int(max(m, robots[0].num_joint - 1)) if algo == kernel.CQL else None
        capacity = max(held, rows)
        if team.adapter.sparse:
            # rows for every state max_states allows, within the budget: zeroed memory that the
            # system lends page by page as the rows are first written, so that nothing is
            # copied as the tables grow (`_reserve_rows` grows them when the budget held less)
            capacity = max(capacity, held + 3, team.adapter.max_states + 3)
            record = _record_bytes(algo, distinct, len(robots), width, m, counts)
            capacity = team.budget.rows_within(capacity, held + 3, record, team.buffer_bytes())
        q, n_sa, n_s, hist = state_records(capacity, distinct, width, m, counts, history)
        # DistributedQ's policy (-1: none yet); a stub for the others, which never read it
        policy_rows = capacity if algo == kernel.DISTRIBUTED_Q else 1
        policy = np.full((policy_rows, len(robots)), -1, dtype=np.int64)
        gmin = np.zeros((distinct, 2), dtype=np.int64)
        return cls(q, n_sa, n_s, hist, policy, gmin, capacity, distinct)

    def learners(self, explored, ring, counters, keys, num_robots: int) -> kernel.Learners:
        """The kernel's `Learners` of these records; one shared table is seen by every robot
        (a robot axis of stride 0)."""
        q, n_sa, n_s, hist, gmin = self.q, self.n_sa, self.n_s, self.hist, self.gmin
        if self.distinct == 1 and num_robots > 1:
            q, n_sa, n_s, hist = (_on_every_robot(a, num_robots, 1) for a in (q, n_sa, n_s, hist))
            gmin = _on_every_robot(gmin, num_robots, 0)
            counters = _on_every_robot(counters, num_robots, 0)
            ring = kernel.Ring(*(_on_every_robot(a, num_robots, 0) for a in ring))
        return kernel.Learners(
            q=q, n_sa=n_sa, n_s=n_s, hist=hist, policy=self.policy, gmin=gmin,
            explored=explored, ring=ring, counters=counters, keys=keys, distinct=self.distinct,
        )  # fmt: skip


class CompiledTables:
    """A team's learners as the kernel's arrays: the per-state records, the replay rings, the
    streams, and with sparse tables the rows' joint states (`kernel.Keys`).

    The team keeps them (``TabularTeam.compiled``) from one compiled call to the next, so that
    learning in chunks and compiled evaluation never convert the tables to Python lists (with 4
    robots that would cost minutes and gigabytes per call); while they are kept they are the
    current tables, and reading ``team.learners`` loads them into the Python learners first
    (`write_back`)."""

    def __init__(
        self, team, algo: int, robots: list, arrays: kernel.Learners, streams, largest: int
    ) -> None:
        """Tables as they are (made by `packed` or `grown`): `largest`, the largest count when
        they were made, bounds what their count type takes (`fits`)."""
        # (a weak reference: the team holds these tables, and a cycle would keep gigabytes
        # alive after the team is dropped, until the garbage collector's next full pass)
        self._team, self.robots, self.algo = weakref.ref(team), robots, algo
        self._call_args: tuple[kernel.Hyper, kernel.Env, kernel.Scratch] | None = None
        self.arrays, self.streams = arrays, streams
        self.count_bound = 2**31 if arrays.n_s.dtype == np.int32 else 2**63
        self.largest, self.steps_at_pack = largest, team.num_timesteps
        self.layout = kernel.Layout(
            own=np.array([list(learner.own) for learner in robots], dtype=np.int64),
            rest=np.array([list(learner.rest) for learner in robots], dtype=np.int64),
            stride=np.array([learner.stride for learner in robots], dtype=np.int64),
            num_own=np.array([learner.num_own for learner in robots], dtype=np.int64),
            width=np.array([learner.width for learner in robots], dtype=np.int64),
            team_strides=np.array(team.adapter.strides, dtype=np.int64),
        )

    @classmethod
    def packed(
        cls,
        team,
        algo: int,
        total_timesteps: int,
        replay: bool = True,
        tables: list[dict[str, np.ndarray]] | None = None,
        joint_states: np.ndarray | None = None,
    ) -> CompiledTables:
        """The team's Python learners' tables, or checked `tables` (as `tables()` gives them:
        a loaded file's, with sparse tables its rows' `joint_states`), packed for a call of
        `total_timesteps` steps (`replay`: with the replay rings)."""
        robots = _robots(team)
        if tables is None:
            with _gc_paused():
                first = robots[0].tables()  # (one table while the robots share one)
                shared = team.tables_shared()
                tables = [first if shared or k == 0 else r.tables() for k, r in enumerate(robots)]
        held = len(tables[0]["q"])
        largest = max(int(t[key].max(initial=0)) for t in tables for key in ("n_sa", "n_s"))
        # CQL's and JointActionQ's robots update one joint-action row identically (one reward,
        # one next state, one step size): while their tables are equal, kept once
        distinct = 1 if _shared(algo, tables) else len(robots)
        records = _Records.allocate(
            team, algo, robots, distinct, held, held, largest + total_timesteps
        )
        for r, t in enumerate(tables[:distinct]):
            width = robots[r].width
            records.q[:held, r, :width] = t["q"]
            records.n_sa[:held, r, :width] = t["n_sa"]
            records.n_s[:held, r] = t["n_s"]
            if "history" in t:
                records.hist[:held, r, 2:] = t["history"]
                records.hist[:held, r, 1] = (t["history"] >= 0).sum(axis=1)
                records.gmin[r] = t["global_min"]
            if "policy" in t:
                records.policy[:held, r] = t["policy"]
        ring, counters = _replay_arrays(robots[:distinct], tables[:distinct], replay)
        if joint_states is None and team.adapter.sparse:
            joint_states = team.adapter.sparse_joint_states()
        keys = _keys(joint_states, records.capacity, float(team.config.q_init))
        explored = np.array([learner.explored for learner in robots], dtype=np.bool_)
        arrays = records.learners(explored, ring, counters, keys, len(robots))
        streams = stream_arrays([learner.stream for learner in robots], _draws_beyond(algo, robots))
        return cls(team, algo, robots, arrays, streams, largest)

    @classmethod
    def grown(cls, previous: CompiledTables, total_timesteps: int, rows: int = 0) -> CompiledTables:
        """`previous`, the team's kept tables, copied block of rows by block into tables with
        room for `rows` states (sparse tables: within the budget) and a count type that takes
        `total_timesteps` more steps; the replay rings, keys and streams as they are."""
        team, algo, robots, old = previous.team, previous.algo, previous.robots, previous.arrays
        held, distinct = previous.rows, old.distinct
        largest = previous.largest + team.num_timesteps - previous.steps_at_pack
        capacity = max(rows, len(old.keys.states) if old.keys.on else 0)
        records = _Records.allocate(
            team, algo, robots, distinct, held, capacity, largest + total_timesteps
        )
        for begin in range(0, held, COPY_ROWS):
            block = slice(begin, min(held, begin + COPY_ROWS))
            records.q[block] = old.q[block, :distinct]
            records.n_sa[block] = old.n_sa[block, :distinct]
            records.n_s[block] = old.n_s[block, :distinct]
            if algo == kernel.CQL:
                records.hist[block] = old.hist[block, :distinct]
        kept = min(held, len(records.policy))
        records.policy[:kept] = old.policy[:kept]
        records.gmin[:] = old.gmin[:distinct]
        ring, counters = _kept_ring(old, distinct)
        keys = _grown_keys(old.keys, records.capacity)
        arrays = records.learners(old.explored, ring, counters, keys, len(robots))
        return cls(team, algo, robots, arrays, previous.streams, largest)

    @property
    def team(self):
        """The team whose tables these are."""
        team = self._team()
        assert team is not None  # (the team holds its tables)
        return team

    @property
    def k(self) -> int:
        """The draws a decision may take beyond a refill (CQL's sample size; 1 otherwise)."""
        return _draws_beyond(self.algo, self.robots)

    def reserve(self, team) -> CompiledTables:
        """These tables, or the team's new ones where they lacked room for a step: the rows
        one step may number (`_reserve_rows`) and a count type that takes one more step."""
        compiled = self if self.fits(1) else CompiledTables.grown(self, 1)
        team.compiled = compiled
        return _reserve_rows(team, compiled, self.algo, 1)

    @property
    def rows(self) -> int:
        """The states the tables hold."""
        keys = self.arrays.keys
        return int(keys.held[0]) if keys.on else len(self.arrays.q)

    def fits(self, total_timesteps: int) -> bool:
        """Whether the counts' integer type takes `total_timesteps` more steps (else the tables
        are packed again, with int64 counts: once, after 2**31 steps at the most)."""
        largest = self.largest + self.team.num_timesteps - self.steps_at_pack
        return largest + total_timesteps < self.count_bound

    def tables(self, r: int, lazy: bool = False) -> dict[str, Any]:
        """Robot r's tables as `TabularLearner.tables()` gives them; `lazy`: the per-state ones
        as `BlockTable`s (read block by block: `TabularTeam.save` streams them)."""
        arrays, rows, w = self.arrays, self.rows, int(self.layout.width[r])
        per_state: dict[str, tuple[np.ndarray, Callable | None]] = {
            "q": (arrays.q[:rows, r, :w], None),
            "n_sa": (arrays.n_sa[:rows, r, :w], None),
            "n_s": (arrays.n_s[:rows, r], None),
        }
        if self.algo == kernel.CQL:
            per_state["history"] = (arrays.hist[:rows, r], _ordered_history)
        if self.algo == kernel.DISTRIBUTED_Q:
            per_state["policy"] = (arrays.policy[:rows, r], None)
        tables: dict[str, Any] = {}
        for name, (view, convert) in per_state.items():
            dtype = np.float64 if name == "q" else np.int64
            table = BlockTable(view, dtype, convert)
            tables[name] = table if lazy else np.asarray(table)
        if self.algo == kernel.CQL:
            tables["global_min"] = arrays.gmin[r].copy()
        if self.robots[r].replay:
            counters = arrays.counters[r]
            held = min(int(counters[0]), arrays.ring.s.shape[1])
            for buffer, name in zip(arrays.ring, COLUMNS, strict=True):
                tables[f"replay_{name}"] = buffer[r, :held]
            tables["replay_counters"] = counters.copy()
        return tables

    def stream_states(self) -> list[dict]:
        """The robots' streams as `UniformStream.get_state()` gives them."""
        return [
            {"bit_generator": rng.bit_generator.state, "rest": row[pos:length].tolist()}
            for rng, (pos, length), row in zip(
                self.streams.rngs, self.streams.pos, self.streams.buf, strict=True
            )
        ]

    def joint_states(self) -> np.ndarray:
        """Sparse tables: each row's joint state, in row order (the kernel's numbering, which
        the team's state keys take only when the tables go to the Python learners)."""
        keys = self.arrays.keys
        return keys.states[: keys.held[0]]

    def python_bytes(self) -> int:
        """What the Python learners' tables of these rows would take (`write_back`)."""
        per_state = sum(robot.python_state_bytes() for robot in self.robots[: self.arrays.distinct])
        return self.rows * per_state

    def decide(self, state: int, explore: bool, insert: bool, streams: kernel.Streams) -> int:
        """The team's joint action at learner state `state` (`loop.decide`: `TabularTeam.act`
        with `explore` and `insert`, `predict` without `insert`), drawing from `streams`; the
        robots' ``explored`` flags set. A new row needs room (`reserve`)."""
        hyper, env, work = self._calls()
        return int(
            loop.decide(state, explore, insert, hyper, env, self.arrays, self.layout, streams, work)
        )

    def update(self, state: int, joint: int, rewards, next_state: int, ended) -> None:
        """`TabularTeam.observe` of one transition (`loop.update`): ``rewards[r]``, ``ended[r]``
        for each of the ``arrays.distinct`` tables."""
        hyper, _, work = self._calls()
        loop.update(
            state, joint, np.asarray(rewards, dtype=np.float64), next_state,
            np.asarray(ended, dtype=np.bool_), hyper, self.arrays, self.layout, self.streams,
            work,
        )  # fmt: skip

    def _calls(self) -> tuple[kernel.Hyper, kernel.Env, kernel.Scratch]:
        """The hyperparameters, an env stub and scratch of `decide` and `update` (made once)."""
        if self._call_args is None:
            hyper = hyperparameters(self.team, self.algo)._replace(speculate=kernel.SPECULATE_NONE)
            num_joint = self.robots[0].num_joint
            self._call_args = (hyper, _env_stub(num_joint), scratch(self.layout, hyper, num_joint))
        return self._call_args

    def write_back(self) -> None:
        """Load the tables, streams and flags into the Python learners (and the rows' joint
        states into the team's state keys)."""
        team = self.team
        if self.arrays.keys.on:
            team.adapter.number_joint_states(self.joint_states())
        with _gc_paused():  # the new tables are many small lists: no collection per thousand
            tables = [
                self.tables(min(r, self.arrays.distinct - 1)) for r in range(len(self.robots))
            ]
            team.load_learner_tables(tables)
        for r, learner in enumerate(self.robots):
            learner.explored = bool(self.arrays.explored[r])
        write_streams([learner.stream for learner in self.robots], self.streams)


class BlockTable:
    """A per-state table of the kernel's records as `TabularLearner.tables()` has it (`dtype`,
    `convert`: a block's rows to the table's), read `COPY_ROWS` rows at a time (`blocks`) or
    whole (``np.asarray``)."""

    def __init__(self, view: np.ndarray, dtype, convert: Callable | None = None) -> None:
        self.view, self.dtype, self.convert = view, np.dtype(dtype), convert
        tail = convert(view[:0]).shape[1:] if convert is not None else view.shape[1:]
        self.shape = (len(view), *tail)

    def blocks(self):
        for start in range(0, max(len(self.view), 1), COPY_ROWS):
            block = self.view[start : start + COPY_ROWS]
            yield (self.convert(block) if self.convert is not None else block).astype(self.dtype)

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        whole = np.concatenate(list(self.blocks())) if len(self.view) else np.zeros(self.shape)
        return whole.astype(dtype or self.dtype, copy=False)


def _ordered_history(hist: np.ndarray) -> np.ndarray:
    """History rings ``[start, length, entries...]`` as rows of entries, oldest first, -1 after
    the last (`CoordinatedQLearner.tables`)."""
    hist = hist.astype(np.int64)
    m = hist.shape[1] - 2
    start, length = hist[:, :1], hist[:, 1:2]
    ordered = np.take_along_axis(hist[:, 2:], (start + np.arange(m)) % m, axis=1)
    ordered[np.arange(m) >= length] = -1
    return ordered


def compiled_tables(
    team, tables: list[dict[str, np.ndarray]], joint_states: np.ndarray | None
) -> CompiledTables:
    """The kept kernel arrays of a team whose (checked) `tables` were just read from a file
    (`TabularTeam.load` with ``backend="numba"``; sparse tables: their rows' `joint_states`):
    its Python learners stay empty until read."""
    return CompiledTables.packed(
        team, _algorithm(team), 0, tables=tables, joint_states=joint_states
    )


def _shared(algo: int, tables: list[dict]) -> bool:
    """Whether the robots' tables are one joint-action table (`CompiledTables`)."""
    if algo not in (kernel.CQL, kernel.JOINT_ACTION_Q) or len(tables) == 1:
        return False
    first = tables[0]
    return all(
        first.keys() == t.keys() and all(np.array_equal(first[k], t[k]) for k in first)
        for t in tables[1:]
    )


def _on_every_robot(array: np.ndarray, robots: int, axis: int) -> np.ndarray:
    """`array`, whose robot `axis` has length 1, seen by every robot: that axis of length
    `robots` and stride 0."""
    shape = list(array.shape)
    strides = list(array.strides)
    shape[axis], strides[axis] = robots, 0
    return np.lib.stride_tricks.as_strided(array, tuple(shape), tuple(strides))


def _keys(joint_states: np.ndarray | None, capacity: int, q_init: float) -> kernel.Keys:
    """`kernel.Keys` of tables with room for `capacity` rows: dense ones (None), or sparse ones
    whose rows hold `joint_states`, hashed."""
    if joint_states is None:
        stub = np.zeros(1, dtype=np.int64)
        return kernel.Keys(False, stub, stub, np.array([capacity], dtype=np.int64), 0.0)
    keys = _empty_keys(capacity, q_init)
    keys.states[: len(joint_states)] = joint_states
    keys.held[0] = len(joint_states)
    learner_kernel.rehash(keys)
    return keys


def _empty_keys(capacity: int, q_init: float) -> kernel.Keys:
    size = 1 << max(4, (2 * capacity - 1).bit_length())  # at most half full
    return kernel.Keys(
        True,
        np.zeros(size, dtype=np.int64),
        np.zeros(capacity, dtype=np.int64),
        np.zeros(1, dtype=np.int64),
        q_init,
    )


def _grown_keys(keys: kernel.Keys, capacity: int) -> kernel.Keys:
    if not keys.on:
        return keys
    if capacity <= len(keys.states):
        return keys
    grown = _empty_keys(capacity, keys.q_init)
    count = int(keys.held[0])
    grown.states[:count] = keys.states[:count]
    grown.held[0] = count
    learner_kernel.rehash(grown)
    return grown


def stream_arrays(streams, k: int = 1) -> kernel.Streams:
    """`UniformStream`s as the kernel reads them: their Generators, and each one's unread rest
    in a row of ``buf`` (``pos[r] = [read, held]``) with room for a refill after the draws of
    an unfinished decision (at most k + 2 of them)."""
    rests = [stream.get_state()["rest"] for stream in streams]
    buf = np.zeros((len(streams), max([BLOCK, *map(len, rests)]) + BLOCK + k + 2))
    pos = np.zeros((len(streams), 2), dtype=np.int64)
    for r, rest in enumerate(rests):
        buf[r, : len(rest)] = rest
        pos[r, 1] = len(rest)
    return kernel.Streams(tuple(stream.rng for stream in streams), buf, pos, BLOCK)


def write_streams(streams, arrays: kernel.Streams) -> None:
    """The kernel's stream buffers back into the `UniformStream`s (their Generators advanced
    in place)."""
    for stream, (pos, length), row in zip(streams, arrays.pos, arrays.buf, strict=True):
        stream.set_state(
            {"bit_generator": stream.rng.bit_generator.state, "rest": row[pos:length].tolist()}
        )


def _replay_arrays(learners, tables, learns: bool) -> tuple[kernel.Ring, np.ndarray]:
    """The replay rings as ``(robot, slot)`` arrays, one per field, a slot for every transition
    the buffers keep, and the ``[added, draws]`` counters (stubs without replay, or when the
    tables are packed for a call that does not learn: not `learns`)."""
    num_robots = len(learners)
    counters = np.zeros((num_robots, 2), dtype=np.int64)
    if not learners[0].replay or not learns:
        return kernel.Ring(*(np.zeros((num_robots, 1), dtype) for dtype in DTYPES)), counters
    held = [len(t["replay_s"]) for t in tables]
    # every slot of the buffer up front: zeroed memory the system lends page by page as the
    # slots are first written, so that no later call copies the rings (or the tables) to grow
    room = learners[0].buffer.capacity
    ring = kernel.Ring(*(np.zeros((num_robots, room), dtype) for dtype in DTYPES))
    for r, t in enumerate(tables):
        for buffer, name in zip(ring, COLUMNS, strict=True):
            buffer[r, : held[r]] = t[f"replay_{name}"]
        counters[r] = t["replay_counters"]
    return ring, counters


def _kept_ring(old: kernel.Learners, distinct: int) -> tuple[kernel.Ring, np.ndarray]:
    """`old`'s replay rings and counters (the first `distinct` robots'), as they are: they hold
    a slot for every transition the buffers keep (`_replay_arrays`)."""
    return kernel.Ring(*(a[:distinct] for a in old.ring)), old.counters[:distinct].copy()


@contextlib.contextmanager
def _gc_paused():
    """No cyclic garbage collection inside: converting the tables allocates tens of thousands
    of lists (none cyclic), and the collections they trigger cost more than the conversion."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


def hyperparameters(team, algo: int) -> kernel.Hyper:
    """The learners' hyperparameters and schedule tables as the kernel reads them."""
    explore, temperature, step = _schedules(team)
    learner = _robots(team)[0]
    epsilon, k, m = None, 0, 0
    if algo == kernel.CQL:
        epsilon, k, m = learner.epsilon, learner.k, learner.m
        if type(epsilon) is not Epsilon:
            raise NotImplementedError(
                f"backend='numba' knows the Epsilon schedule only, got {type(epsilon).__name__}"
            )
    return kernel.Hyper(  # each field of one Python type: one compiled kernel
        algo=algo,
        gamma=float(learner.gamma),
        explore_start=float(explore.start),
        explore_scale=float(explore.scale),
        explore_power=float(explore.power),
        temperature_start=float(temperature.start),
        temperature_scale=float(temperature.scale),
        temperature_power=float(temperature.power),
        omega=float(step.omega),
        constant_step=step.constant is not None,
        alpha=float(step.constant) if step.constant is not None else 0.0,
        beta=float(learner.beta) if algo == kernel.HYSTERETIC_Q else 0.0,
        epsilon_global=epsilon is not None and epsilon.scope == "global",
        epsilon_c=float(epsilon.c) if epsilon is not None else 0.0,
        epsilon_p=float(epsilon.p) if epsilon is not None else 0.0,
        k=int(k),
        m=int(m),
        tie_value=algo == kernel.CQL and learner.tie_break == "value",
        replay=int(learner.replay),
        neumaier=sys.version_info >= (3, 12),
        speculate=SPECULATE.get(algo, kernel.SPECULATE_NONE),
        schedules=schedule_tables(explore, temperature, step, epsilon),
    )


def scratch(layout: kernel.Layout, hyper: kernel.Hyper, num_joint: int) -> kernel.Scratch:
    """The kernel's scratch arrays (it cannot allocate)."""
    max_own = int(layout.num_own.max())
    return kernel.Scratch(
        vals=np.empty(max_own),
        weights=np.empty(max_own),
        best=np.empty(max(max_own, num_joint), dtype=np.int64),
        positions=np.empty(max(hyper.m, 1), dtype=np.int64),
        sample=np.empty(max(hyper.k, 1), dtype=np.int64),
        actions=np.empty(len(layout.width), dtype=np.int64),
    )


FILTER_ERROR = (
    "the compiled belief filter met a sensor reading of zero likelihood (the Python wrapper "
    "would warn and restart the belief; with filter_noise == sensor_noise only an underflow of "
    "the true state's probability does this); use backend='python'"
)


# ---------------------------------------------------------------------- the loop
def learn_compiled(
    team,
    total_timesteps: int,
    callback: Callable[[dict], bool | None] | None = None,
    log_interval: int = 1000,
    progress_bar: bool = False,
):
    """`TabularTeam.learn` with the loop compiled; the same results, returns `team`."""

    world, wrapper = check_env(team)
    env = team.env  # the world, or the belief wrapper around it
    algo = _algorithm(team)
    optimal = team.optimal_mask()  # indexed by the true joint state, as the kernel's ``s``
    team.begin_learning()
    if not env.agents:
        raise ValueError("the env's episode is over: it needs reset() before learning continues")
    if any(
        team.adapter.mask(a, team.training.observations, team.training.infos) is not None
        for a in env.agents
    ):
        raise NotImplementedError("backend='numba' does not support action masks")
    total_timesteps, log_interval = int(total_timesteps), int(log_interval)

    num_joint = _robots(team)[0].num_joint
    compiled = team.compiled
    if compiled is None:
        compiled = team.compiled = CompiledTables.packed(team, algo, total_timesteps)
    elif not compiled.fits(total_timesteps):
        compiled = team.compiled = CompiledTables.grown(compiled, total_timesteps)
    hyper = hyperparameters(team, algo)
    env_arrays = _env_arrays(world, num_joint, reset=False)
    if team.adapter.sparse or env_arrays.factored:  # the likely next states are not tabled
        hyper = hyper._replace(speculate=kernel.SPECULATE_NONE)
    belief = belief_arrays(wrapper, world.model if wrapper is not None else None)
    acc = np.zeros(kernel.NUM_ACC, dtype=np.int64)
    acc[kernel.A_TOTAL_EPISODES] = team.training.episodes
    acc[kernel.A_TIMESTEPS] = team.num_timesteps
    facc = np.array([0.0, team.training.episode_return, team.training.cumulative])

    if callback is not None:
        chunk = log_interval
    elif progress_bar:
        chunk = max(log_interval, PROGRESS_CHUNK // log_interval * log_interval)
    else:
        chunk = total_timesteps
    max_rows = min(chunk, total_timesteps) // log_interval + 1
    irows = np.zeros((max_rows, kernel.NUM_ACC), dtype=np.int64)
    frows = np.zeros((max_rows, kernel.NUM_FACC))
    counters = kernel.Progress(
        acc=acc,
        facc=facc,
        irows=irows,
        frows=frows,
        # (bool, 2-D, C order, writeable, dense or factored: one compiled signature)
        optimal=np.ascontiguousarray(
            optimal if optimal is not None else np.zeros((1, 1)), dtype=np.bool_
        ),
        has_optimal=optimal is not None,
        log_interval=log_interval,
        stop_at_log=callback is not None,
    )
    work = scratch(compiled.layout, hyper, num_joint)
    progress = ProgressLine(total_timesteps) if progress_bar else None

    def write_back() -> None:
        _write_back(team, compiled, world, wrapper, counters, env_arrays, belief)

    start = tick = time.perf_counter()
    remaining, stopped = total_timesteps, False
    try:
        while remaining > 0 and not stopped:
            compiled = _reserve_rows(team, compiled, algo, remaining)
            first_step = int(acc[kernel.A_TIMESTEPS])
            t0 = time.perf_counter()
            done, rows = loop.run(
                min(remaining, chunk), hyper, env_arrays, belief, compiled.streams,
                compiled.arrays, compiled.layout, counters, work,
            )  # fmt: skip
            t1 = time.perf_counter()
            remaining -= done
            if belief.state.ints[kernel.B_ERROR]:
                raise RuntimeError(FILTER_ERROR)
            for i in range(rows):
                step = int(irows[i, kernel.A_TIMESTEPS])
                now = t0 + (t1 - t0) * (step - first_step) / max(done, 1)
                stats = IntervalStats(
                    steps=int(irows[i, kernel.A_STEPS]),
                    decisions=int(irows[i, kernel.A_DECISIONS]),
                    coordinated=int(irows[i, kernel.A_COORDINATED]),
                    optimal=int(irows[i, kernel.A_OPTIMAL]),
                    collisions=int(irows[i, kernel.A_COLLISIONS]),
                    returns_sum=float(frows[i, kernel.G_RETURNS]),
                    episodes=int(irows[i, kernel.A_EPISODES]),
                )
                team.num_timesteps = step
                team.training.episodes = int(irows[i, kernel.A_TOTAL_EPISODES])
                team.training.cumulative = float(frows[i, kernel.G_CUMULATIVE])
                row = team.log_row(stats, now - start, stats.steps / max(now - tick, 1e-9))
                tick = now
                if progress:
                    progress.update(step)
                if callback is not None:
                    write_back()  # the callback may predict or save: the current state
                    stopped = callback(row) is False
                    # reading `team.learners` loaded the tables into Python: the kernel's stay
                    # the current ones (what a callback changes in the learners is not learned)
                    team.compiled = compiled
    finally:
        write_back()
        if progress:
            progress.close()
    return team


def _env_arrays(world, num_joint: int, reset: bool) -> kernel.Env:
    """The world's tables and simulation state (`TeamNavEnv.get_sim_state`) as the kernel's
    `kernel.Env`; `reset`: the episode has just been reset (no collision yet).

    The tables are the dense model's (`env_tables`) for games of at most `MEMO_ROWS` (state,
    joint action) rows, where the Python env too steps from joint rows, else the robots' motion
    (`motion_tables`), without reading ``world.model`` (which would build or refuse it)."""
    dynamics = world.dynamics
    if dynamics.num_states - 1 > np.iinfo(np.int64).max:
        raise ValueError(
            f"backend='numba' keeps joint states in int64 (at most 2**63): this world has "
            f"{dynamics.num_states:,}; use backend='python'"
        )
    sim = world.get_sim_state()
    rest = sim["uniforms"]
    buf = np.zeros(max(ENV_BLOCK, len(rest)))
    buf[: len(rest)] = rest
    collision = 0 if reset else int(sim["last_collision"])
    ints = np.array(
        [0, len(rest), sim["state"], sim["cycles"], collision, int(reset)], dtype=np.int64
    )
    factored = dynamics.num_states * num_joint > MEMO_ROWS
    return kernel.Env(
        factored=factored,
        tables=_ENV_STUB if factored else env_tables(world.model),
        motion=motion_tables(world) if factored else _MOTION_STUB,
        rng=world.np_random,
        buf=buf,
        ints=ints,
        block=ENV_BLOCK,
        max_cycles=int(world.max_cycles),
        num_joint=int(num_joint),
    )


def _env_write_back(world, env: kernel.Env, agents) -> None:
    """The kernel's env state back into the world (`TeamNavEnv.set_sim_state`)."""
    ints = env.ints
    world.set_sim_state(
        {
            "uniforms": env.buf[ints[kernel.E_POS] : ints[kernel.E_LEN]].tolist(),
            "state": int(ints[kernel.E_STATE]),
            "cycles": int(ints[kernel.E_CYCLES]),
            "last_collision": bool(ints[kernel.E_COLLISION]),
            "agents": list(agents),
        }
    )


def _reserve_rows(team, compiled: CompiledTables, algo: int, remaining: int) -> CompiledTables:
    """`compiled`, its sparse tables grown (doubled, within ``max_states`` and the team's table
    budget) when a kernel call could run out of rows: it numbers at most 3 states before it
    checks (the current one, a step's next state and a reset's). The rows are sized for
    ``max_states`` up front, so this grows them only after the budget (``max_table_bytes``) was
    raised; otherwise it raises the error `TabularTeam` raises when neither allows the rows."""
    keys = compiled.arrays.keys
    count, capacity = int(keys.held[0]), len(keys.states)
    if not keys.on or count + 3 <= capacity:
        return compiled
    limit = team.adapter.max_states
    if count > limit:
        raise team.adapter.states_full_error()  # the Python loop's error at this state
    team.compiled = CompiledTables.grown(
        compiled, remaining, rows=min(max(2 * capacity, count + 3), limit + 3)
    )
    return team.compiled


def _write_back(
    team,
    compiled: CompiledTables,
    world,
    wrapper,
    counters: kernel.Progress,
    env: kernel.Env,
    belief,
) -> None:
    """The kernel's counters and env back into the team, the world and the wrapper (the
    learners' tables, and with sparse tables their rows' numbering, stay in
    ``team.compiled``)."""
    acc, facc = counters.acc, counters.facc
    team.num_timesteps = int(acc[kernel.A_TIMESTEPS])
    team.training.episodes = int(acc[kernel.A_TOTAL_EPISODES])
    team.training.cumulative = float(facc[kernel.G_CUMULATIVE])
    team.training.episode_return = float(facc[kernel.G_EPISODE_RETURN])
    team.training.pending_keys = None
    _env_write_back(world, env, world.possible_agents)
    state = int(env.ints[kernel.E_STATE])
    infos: dict[str, dict[str, Any]]
    if env.ints[kernel.E_RESET]:
        infos = {agent: {"collision": False} for agent in world.agents}
    else:
        infos = {agent: {"collision": world.last_collision} for agent in world.agents}
    if wrapper is None:
        team.training.observations = dict.fromkeys(world.agents, world.observation_of(state))
        team.training.infos = infos
    else:
        belief_write_back(wrapper, belief.state)
        team.training.observations, team.training.infos = wrapper.outputs(infos)


# ---------------------------------------------------------------------- evaluation
def _check_eval_env(team, env) -> tuple[Any, Any]:
    """``(world, wrapper)`` of an evaluation env, or a clear error."""
    from topo_nav_env.core import TeamNavEnv
    from topo_nav_env.wrappers import BeliefStateWrapper

    if env is team.env:
        raise ValueError(
            "evaluate_compiled resets the env it runs: pass another instance of the world "
            "(the team's own env holds its learning episode)"
        )
    adapter = team.adapter
    if not (adapter.key_is_joint_pose or (adapter.sparse and adapter.keyed_by == "model")):
        raise ValueError(
            f"evaluate_compiled needs learners keyed by the joint pose their robot observes; "
            f"these are keyed by {adapter.keyed_by!r}"
        )
    world, wrapper = env, None
    if isinstance(env, BeliefStateWrapper):
        world, wrapper = env.env, env
        if env.output != "mls" or env.filter_noise != env.sensor_noise:
            raise ValueError(
                "evaluate_compiled runs BeliefStateWrapper(world, output='mls') with "
                f"filter_noise == sensor_noise, got output={env.output!r}, filter_noise="
                f"{env.filter_noise}, sensor_noise={env.sensor_noise}"
            )
    if not isinstance(world, TeamNavEnv):
        raise ValueError(
            "evaluate_compiled runs a topo_nav world (a TeamNavEnv) or "
            f"BeliefStateWrapper(world, output='mls') around one, got {type(env).__name__}"
        )
    if world.render_mode == "human":
        raise ValueError("evaluate_compiled cannot render; use render_mode=None")
    mine, theirs = adapter.counts, world.joint_counts()
    if (tuple(mine.pose_counts), tuple(mine.action_counts)) != (
        tuple(theirs.pose_counts),
        tuple(theirs.action_counts),
    ):
        raise ValueError(
            f"the env's world has pose counts {theirs.pose_counts} and action counts "
            f"{theirs.action_counts}, the team's {mine.pose_counts} and {mine.action_counts}"
        )
    return world, wrapper


def evaluate_compiled(team, env, episodes: int, seed: int | None, gamma: float | None = None):
    """`episodes` episodes of ``team.predict`` on `env`, compiled; per-episode arrays.

    Draw for draw the Python loop::

        obs, infos = env.reset(seed=seed)             # then env.reset() before each further one
        while env.agents:
            obs, rewards, terms, truncs, infos = env.step(team.predict(obs))
            reward = rewards[first agent]
            discounted += discount * reward; discount *= gamma; undiscounted += reward
            collisions += any(info["collision"] for info in infos.values()); length += 1

    `env` is a topo_nav world or ``BeliefStateWrapper(world, output="mls")`` (filter_noise ==
    sensor_noise), another instance than the team's; `gamma` defaults to its model's. The
    team's tables are only read; its predict streams advance and its learners' ``explored``
    flags end False, as after ``predict``; `env` ends as after the loop (its last episode over).
    Returns ``{"discounted_return", "return", "success", "collisions", "length"}``, arrays of
    one entry per episode, success = every robot reached its goal (terminated) and no step of
    the episode had a collision.
    """
    if not isinstance(episodes, int | np.integer) or episodes < 1:
        raise ValueError(f"episodes must be a positive integer, got {episodes!r}")
    world, wrapper = _check_eval_env(team, env)
    gamma = world.gamma if gamma is None else gamma
    if not isinstance(gamma, int | float) or not 0 < gamma <= 1:
        raise ValueError(f"gamma must be in (0, 1], got {gamma!r}")
    algo = _algorithm(team)
    env.reset(seed=seed)
    # the tables are only read: the kernel's own when the team keeps them, else packed for it
    compiled = team.compiled or CompiledTables.packed(team, algo, 0, replay=False)
    hyper = hyperparameters(team, algo)._replace(gamma=float(gamma))
    streams = stream_arrays(team.predict_streams, max(hyper.k, 1))
    num_joint = compiled.robots[0].num_joint
    env_arrays = _env_arrays(world, num_joint, reset=True)
    belief = belief_arrays(wrapper, world.model if wrapper is not None else None)
    layout = compiled.layout
    returns = np.zeros((episodes, 2))
    counts = np.zeros((episodes, 3), dtype=np.int64)
    done = loop.evaluate(
        episodes, hyper, env_arrays, belief, streams, compiled.arrays, layout,
        scratch(layout, hyper, num_joint), returns, counts,
    )  # fmt: skip
    write_streams(team.predict_streams, streams)
    compiled.arrays.explored[:] = False  # as after `predict`
    if team.compiled is None:
        for learner in compiled.robots:
            learner.explored = False
    _env_write_back(world, env_arrays, [])
    if wrapper is not None:
        belief_write_back(wrapper, belief.state)
    if done < episodes:
        raise RuntimeError(FILTER_ERROR)
    return {
        "discounted_return": returns[:, 0],
        "return": returns[:, 1],
        "success": (counts[:, 0] == 1) & (counts[:, 1] == 0),
        "collisions": counts[:, 1],
        "length": counts[:, 2],
    }
