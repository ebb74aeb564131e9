"""`learn_compiled`: a `TabularTeam`'s learners and env as arrays, the kernel, and back.

The conversion goes through the learners' public state: `tables()`/`load_tables()` (what `save`
and `load` use) and `UniformStream.get_state()`/`set_state()`; the env's state is its Generator
``np_random``, the unread rest of its uniform buffer, the joint state and the step counter. After
`learn_compiled` the learners hold ordinary Python tables again, so `predict`, `save`/`load`
and the Python backend continue from exactly where the kernel stopped. The kernel's arrays are
laid out for it (one record per state, see `state_records` and `env_tables`), and the cyclic
garbage collector is paused while the tables are converted (`_gc_paused`: the tens of thousands
of small lists made no garbage, but collecting them cost more than the conversion itself).

Exact equivalence with the Python loop holds because both read every random stream (one per robot,
one for the env) in the same order and refill it in the same blocks from the same Generator, and
the kernel repeats the Python float operations in the same order (Python's ``sum`` of the
Boltzmann weights included: plain on 3.11, Neumaier-compensated on 3.12+).
"""

from __future__ import annotations

import contextlib
import functools
import gc
import sys
import time
import weakref
from collections.abc import Callable
from typing import Any

import numpy as np

from cql_agents import learners as L
from cql_agents.fast import loop
from cql_agents.metrics import IntervalStats, optimal_action_mask
from cql_agents.replay import COLUMNS, DTYPES
from cql_agents.schedules import Epsilon, PowerDecay, StepSize
from cql_agents.streams import BLOCK

try:
    from topo_nav_env.core import _UNIFORM_BLOCK as ENV_BLOCK
except ImportError:  # pragma: no cover
    ENV_BLOCK = 1024

ALGORITHM_CODES: dict[type, int] = {
    L.CoordinatedQLearner: loop.CQL,
    L.JointActionQLearner: loop.JOINT_ACTION_Q,
    L.CentralQLearner: loop.CENTRAL_Q,
    L.IndependentQLearner: loop.INDEPENDENT_Q,
    L.DistributedQLearner: loop.DISTRIBUTED_Q,
    L.HystereticQLearner: loop.HYSTERETIC_Q,
}
PROGRESS_CHUNK = 1 << 20  # steps per kernel call when only the progress bar needs Python
SCHEDULE_SIZE = 4096  # visit counts whose schedule values the kernel looks up instead of pow
# which likely next states the kernel requests early, measured on the maze (CPU steps/s, before
# the decisions were inlined; not re-measured since): CQL
# after the first robot's choice +8% (every joint action's instead: -7%); CentralQ every joint
# action's +15%; IndependentQ none (after the first robot's choice: +-0, every one's: -30%)
SPECULATE = {loop.CQL: loop.SPECULATE_LAST, loop.CENTRAL_Q: loop.SPECULATE_ALL}
RECORD_ALIGN = 64  # bytes: state records start on a cache line


@functools.lru_cache(maxsize=16)
def schedule_tables(explore, temperature, step, epsilon) -> np.ndarray:
    """The schedules at visit counts ``0..SCHEDULE_SIZE-1``, computed by the schedule objects
    themselves (so equal to the Python path by construction); larger counts use ``pow``."""
    counts = range(SCHEDULE_SIZE)
    tables = np.zeros((4, SCHEDULE_SIZE))
    tables[loop.S_EXPLORE] = [explore(n) for n in counts]
    tables[loop.S_TEMPERATURE] = [temperature(n) for n in counts]
    if step.constant is None:
        tables[loop.S_STEP, 1:] = [step(n) for n in counts[1:]]
    if epsilon is not None:
        tables[loop.S_EPSILON] = [epsilon(n) for n in counts]
    tables.flags.writeable = False
    return tables


# ---------------------------------------------------------------------- the env
_ENV_TABLES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def env_tables(model) -> tuple[np.ndarray, ...]:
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
    flags = take(model.next_collisions).astype(np.uint8) * loop.F_COLLISION
    flags |= np.asarray(model.terminal, dtype=np.uint8)[next_states] * loop.F_TERMINAL
    wide = len(rewards) > 2**16  # then 24-byte records with a 4-byte index
    values = (cdf, next_states, index.reshape(cdf.shape), flags)
    outcomes = _outcome_views(_aligned((*cdf.shape, 24 if wide else 16)), wide)
    head = _outcome_views(_aligned((len(cdf), 24 if wide else 16)), wide)
    for full, first, value in zip(outcomes, head, values, strict=True):
        full[...] = value
        first[...] = value[:, 0]
    initial = np.cumsum(model.initial).astype(np.float64)
    initial[-1] = 1.0
    cached = (head, outcomes, rewards, initial)
    _ENV_TABLES[model] = cached
    return cached


def _outcome_views(record: np.ndarray, wide: bool) -> tuple[np.ndarray, ...]:
    """cdf (f8), next state (i4), reward index (u2, or u4 when `wide`) and flags (u1) of
    outcome records (the last axis: 16 or 24 bytes)."""
    return (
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


def check_env(team) -> Any:
    """The team's `TeamNavEnv`, or a clear error naming what the compiled backend needs."""
    from topo_nav_env.core import TeamNavEnv

    adapter, env = team.adapter, team.adapter.env
    need = (
        "backend='numba' needs an env exposing an exact tabular model (env.model and "
        "env.joint_state, as every topo_nav world does)"
    )
    if adapter.keyed_by != "model":
        missing = [name for name in ("model", "joint_state") if not hasattr(env, name)]
        if adapter.keyed_by == "state_fn":
            why = "a state_fn replaces the model's state key"
        else:
            why = f"{type(env).__name__} lacks {' and '.join(missing) or 'them'}"
        raise ValueError(f"{need}: {why}; use backend='python'")
    if not isinstance(env, TeamNavEnv):
        raise ValueError(
            f"{need} and is simulated from that model, so it must be the world itself: "
            f"{type(env).__name__} wraps or replaces a TeamNavEnv and may change its observations "
            "or randomness; use backend='python'"
        )
    if env.render_mode == "human":
        raise ValueError("backend='numba' cannot render while learning; use render_mode=None")
    return env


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
    kind = type(team.learners[0])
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


def pack(team, algo: int, total_timesteps: int = 0) -> dict[str, Any]:
    """The learners' tables, histories, counters and streams as per-state records and
    stacked per-robot arrays."""
    learners = team.learners
    with _gc_paused():
        tables = [learner.tables() for learner in learners]
    num_robots = len(learners)
    num_states = tables[0]["q"].shape[0]
    width = np.array([t["q"].shape[1] for t in tables], dtype=np.int64)
    max_width = int(width.max())
    num_joint = learners[0].num_joint
    # a count grows by at most one a step: int32 unless this call could overflow it
    largest = max(int(t[key].max(initial=0)) for t in tables for key in ("n_sa", "n_s"))
    counts = np.int32 if largest + total_timesteps < 2**31 else np.int64
    m = learners[0].m if algo == loop.CQL else 1
    history = _small_int(max(m, num_joint - 1)) if algo == loop.CQL else None
    q, n_sa, n_s, hist = state_records(num_states, num_robots, max_width, m, counts, history)
    policy = np.full((num_states, num_robots), -1, dtype=np.int64)
    gmin = np.zeros((num_robots, 2), dtype=np.int64)
    for r, t in enumerate(tables):
        q[:, r, : width[r]] = t["q"]
        n_sa[:, r, : width[r]] = t["n_sa"]
        n_s[:, r] = t["n_s"]
        if "history" in t:
            hist[:, r, 2:] = t["history"]
            hist[:, r, 1] = (t["history"] >= 0).sum(axis=1)
            gmin[r] = t["global_min"]
        if "policy" in t:
            policy[:, r] = t["policy"]
    buffers, counters = _replay_arrays(learners, tables, total_timesteps)
    rests = [learner.stream.get_state()["rest"] for learner in learners]
    # room for a refill after the draws of an unfinished decision (at most k + 2 of them)
    k = learners[0].k if algo == loop.CQL else 1
    sbuf = np.zeros((num_robots, max([BLOCK, *map(len, rests)]) + BLOCK + k + 2))
    spos = np.zeros((num_robots, 2), dtype=np.int64)
    for r, rest in enumerate(rests):
        sbuf[r, : len(rest)] = rest
        spos[r, 1] = len(rest)
    return {
        "rngs": tuple(learner.stream.rng for learner in learners),
        "sbuf": sbuf,
        "spos": spos,
        "explored": np.array([learner.explored for learner in learners], dtype=np.bool_),
        "q": q,
        "n_sa": n_sa,
        "n_s": n_s,
        "hist": hist,
        "policy": policy,
        "gmin": gmin,
        "buffers": buffers,
        "counters": counters,
        "own": np.array([list(learner.own) for learner in learners], dtype=np.int64),
        "rest": np.array([list(learner.rest) for learner in learners], dtype=np.int64),
        "stride": np.array([learner.stride for learner in learners], dtype=np.int64),
        "num_own": np.array([learner.num_own for learner in learners], dtype=np.int64),
        "width": width,
        "team_strides": np.array(team.adapter.strides, dtype=np.int64),
        "num_joint": num_joint,
        "m": m,
    }


def _replay_arrays(learners, tables, total_timesteps: int) -> tuple[tuple, np.ndarray]:
    """The replay rings as ``(robot, slot)`` arrays, one per field, sized for the slots this
    call can reach, and the ``[added, draws]`` counters (stubs without replay)."""
    num_robots = len(learners)
    counters = np.zeros((num_robots, 2), dtype=np.int64)
    if not learners[0].replay:
        return tuple(np.zeros((num_robots, 1), dtype) for dtype in DTYPES), counters
    held = [len(t["replay_s"]) for t in tables]
    room = min(learners[0].buffer.capacity, max(held) + total_timesteps)
    buffers = tuple(np.zeros((num_robots, room), dtype) for dtype in DTYPES)
    for r, t in enumerate(tables):
        for buffer, name in zip(buffers, COLUMNS, strict=True):
            buffer[r, : held[r]] = t[f"replay_{name}"]
        counters[r] = t["replay_counters"]
    return buffers, counters


def unpack(team, algo: int, arrays: dict[str, Any]) -> None:
    """Write the kernel's arrays back into the learners' Python tables and streams."""
    m = arrays["m"]
    ordered = None
    if algo == loop.CQL:
        hist = arrays["hist"].astype(np.int64)
        start, length = hist[..., :1], hist[..., 1:2]
        ordered = np.take_along_axis(hist[..., 2:], (start + np.arange(m)) % m, axis=2)
        ordered[np.arange(m) >= length] = -1
    for r, learner in enumerate(team.learners):
        w = int(arrays["width"][r])
        tables = {
            "q": arrays["q"][:, r, :w],
            "n_sa": arrays["n_sa"][:, r, :w],
            "n_s": arrays["n_s"][:, r],
        }
        if ordered is not None:
            tables["history"] = ordered[:, r]
            tables["global_min"] = arrays["gmin"][r]
        if algo == loop.DISTRIBUTED_Q:
            tables["policy"] = arrays["policy"][:, r]
        if learner.replay:
            counters = arrays["counters"][r]
            held = min(int(counters[0]), arrays["buffers"][0].shape[1])
            for buffer, name in zip(arrays["buffers"], COLUMNS, strict=True):
                tables[f"replay_{name}"] = buffer[r, :held]
            tables["replay_counters"] = counters
        with _gc_paused():  # the new tables are many small lists: no collection per thousand
            learner.load_tables(tables)
        learner.explored = bool(arrays["explored"][r])
        pos, length = arrays["spos"][r]
        rng = learner.stream.rng
        learner.stream.set_state(
            {
                "bit_generator": rng.bit_generator.state,
                "rest": arrays["sbuf"][r, pos:length].tolist(),
            }
        )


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


def _params(team, algo: int, optimal_known: bool, log_interval: int, env, arrays) -> tuple:
    explore, temperature, step = _schedules(team)
    learner = team.learners[0]
    fparams = np.zeros(loop.NUM_FPARAMS)
    iparams = np.zeros(loop.NUM_IPARAMS, dtype=np.int64)
    fparams[loop.F_GAMMA] = learner.gamma
    fparams[[loop.F_EXP_START, loop.F_EXP_SCALE, loop.F_EXP_POWER]] = (
        explore.start,
        explore.scale,
        explore.power,
    )
    fparams[[loop.F_TEMP_START, loop.F_TEMP_SCALE, loop.F_TEMP_POWER]] = (
        temperature.start,
        temperature.scale,
        temperature.power,
    )
    fparams[loop.F_OMEGA] = step.omega
    iparams[loop.I_CONST_ALPHA] = step.constant is not None
    fparams[loop.F_ALPHA] = step.constant if step.constant is not None else 0.0
    if algo == loop.HYSTERETIC_Q:
        fparams[loop.F_BETA] = learner.beta
    if algo == loop.CQL:
        epsilon = learner.epsilon
        if type(epsilon) is not Epsilon:
            raise NotImplementedError(
                f"backend='numba' knows the Epsilon schedule only, got {type(epsilon).__name__}"
            )
        fparams[loop.F_EPS_C], fparams[loop.F_EPS_P] = epsilon.c, epsilon.p
        iparams[loop.I_EPS_GLOBAL] = epsilon.scope == "global"
        iparams[loop.I_K], iparams[loop.I_M] = learner.k, learner.m
        iparams[loop.I_TIE_VALUE] = learner.tie_break == "value"
    iparams[loop.I_ALGO] = algo
    iparams[loop.I_NEUMAIER] = sys.version_info >= (3, 12)
    iparams[loop.I_HAS_OPTIMAL] = optimal_known
    iparams[loop.I_MAX_CYCLES] = env.max_cycles
    iparams[loop.I_LOG_INTERVAL] = log_interval
    iparams[loop.I_JOINT] = arrays["num_joint"]
    iparams[loop.I_BLOCK], iparams[loop.I_ENV_BLOCK] = BLOCK, ENV_BLOCK
    iparams[loop.I_SPECULATE] = SPECULATE.get(algo, loop.SPECULATE_NONE)
    iparams[loop.I_REPLAY] = learner.replay
    return fparams, iparams


# ---------------------------------------------------------------------- the loop
def learn_compiled(
    team,
    total_timesteps: int,
    callback: Callable[[dict], bool | None] | None = None,
    log_interval: int = 1000,
    progress_bar: bool = False,
):
    """`TabularTeam.learn` with the loop compiled; the same results, returns `team`."""
    from cql_agents.team import _Progress

    env = check_env(team)
    algo = _algorithm(team)
    model = env.model
    if team._optimal is None:
        team._optimal = optimal_action_mask(model)
    if team._env_needs_reset:
        team._observations, team._infos = env.reset(seed=team._env_seed)
        team._env_needs_reset = False
        team._episode_return, team._episodes, team._cumulative = 0.0, 0, 0.0
    if not env.agents:
        raise ValueError("the env's episode is over: it needs reset() before learning continues")
    if any(team.adapter.mask(a, team._observations, team._infos) is not None for a in env.agents):
        raise NotImplementedError("backend='numba' does not support action masks")
    total_timesteps, log_interval = int(total_timesteps), int(log_interval)

    arrays = pack(team, algo, total_timesteps)
    fparams, iparams = _params(team, algo, team._optimal is not None, log_interval, env, arrays)
    tables = env_tables(model)
    optimal = np.ascontiguousarray(team._optimal, dtype=np.bool_)
    rest = env._uniforms[env._next_uniform :]
    env_buf = np.zeros(max(ENV_BLOCK, len(rest)))
    env_buf[: len(rest)] = rest
    ienv = np.array(
        [0, len(rest), env._state, env._cycles, int(bool(env.last_collision)), 0], dtype=np.int64
    )
    acc = np.zeros(loop.NUM_ACC, dtype=np.int64)
    acc[loop.A_TOTAL_EPISODES] = team._episodes
    acc[loop.A_TIMESTEPS] = team.num_timesteps
    facc = np.array([0.0, team._episode_return, team._cumulative])

    if callback is not None:
        chunk = log_interval
        iparams[loop.I_STOP_AT_LOG] = 1
    elif progress_bar:
        chunk = max(log_interval, PROGRESS_CHUNK // log_interval * log_interval)
    else:
        chunk = total_timesteps
    max_rows = min(chunk, total_timesteps) // log_interval + 1
    irows = np.zeros((max_rows, loop.NUM_ACC), dtype=np.int64)
    frows = np.zeros((max_rows, loop.NUM_FACC))
    progress = _Progress(total_timesteps) if progress_bar else None
    a = arrays
    explore, temperature, step = _schedules(team)
    epsilon = team.learners[0].epsilon if algo == loop.CQL else None
    sched = schedule_tables(explore, temperature, step, epsilon)
    max_own, k = int(a["num_own"].max()), int(iparams[loop.I_K])
    scratch = (  # vals, weights, best, positions, sample, actions (the kernel cannot allocate)
        np.empty(max_own),
        np.empty(max_own),
        np.empty(max(max_own, a["num_joint"]), dtype=np.int64),
        np.empty(max(a["m"], 1), dtype=np.int64),
        np.empty(max(k, 1), dtype=np.int64),
        np.empty(len(team.learners), dtype=np.int64),
    )
    start = tick = time.perf_counter()
    remaining, stopped = total_timesteps, False
    try:
        while remaining > 0 and not stopped:
            first_step = int(acc[loop.A_TIMESTEPS])
            t0 = time.perf_counter()
            done, rows = loop.run(
                min(remaining, chunk), fparams, iparams, sched,
                *tables, optimal, env.np_random, env_buf, ienv,
                a["rngs"], a["sbuf"], a["spos"], a["explored"],
                a["q"], a["n_sa"], a["n_s"], a["hist"], a["policy"],
                a["gmin"], a["buffers"], a["counters"], a["own"], a["rest"], a["stride"], a["num_own"], a["width"],
                a["team_strides"], acc, facc, irows, frows, *scratch,
            )  # fmt: skip
            t1 = time.perf_counter()
            remaining -= done
            for i in range(rows):
                step = int(irows[i, loop.A_TIMESTEPS])
                now = t0 + (t1 - t0) * (step - first_step) / max(done, 1)
                stats = IntervalStats(
                    steps=int(irows[i, loop.A_STEPS]),
                    decisions=int(irows[i, loop.A_DECISIONS]),
                    coordinated=int(irows[i, loop.A_COORDINATED]),
                    optimal=int(irows[i, loop.A_OPTIMAL]),
                    collisions=int(irows[i, loop.A_COLLISIONS]),
                    returns_sum=float(frows[i, loop.G_RETURNS]),
                    episodes=int(irows[i, loop.A_EPISODES]),
                )
                team.num_timesteps = step
                team._episodes = int(irows[i, loop.A_TOTAL_EPISODES])
                team._cumulative = float(frows[i, loop.G_CUMULATIVE])
                row = team._log_row(stats, now - start, stats.steps / max(now - tick, 1e-9))
                tick = now
                if progress:
                    progress.update(step)
                if callback is not None:
                    # the callback may predict or save: give it the current tables
                    _write_back(team, env, algo, arrays, acc, facc, env_buf, ienv)
                    stopped = callback(row) is False
    finally:
        _write_back(team, env, algo, arrays, acc, facc, env_buf, ienv)
        if progress:
            progress.close()
    return team


def _write_back(team, env, algo, arrays, acc, facc, env_buf, ienv) -> None:
    unpack(team, algo, arrays)
    team.num_timesteps = int(acc[loop.A_TIMESTEPS])
    team._episodes = int(acc[loop.A_TOTAL_EPISODES])
    team._cumulative = float(facc[loop.G_CUMULATIVE])
    team._episode_return = float(facc[loop.G_EPISODE_RETURN])
    team._last_key = None
    env._uniforms = env_buf[ienv[loop.E_POS] : ienv[loop.E_LEN]].tolist()
    env._next_uniform = 0
    state = int(ienv[loop.E_STATE])
    env._state, env._cycles = state, int(ienv[loop.E_CYCLES])
    env.last_collision = bool(ienv[loop.E_COLLISION])
    env.agents = env.possible_agents[:]
    obs = env._observation(state)
    team._observations = dict.fromkeys(env.agents, obs)
    if ienv[loop.E_RESET]:
        team._infos = {agent: {} for agent in env.agents}
    else:
        team._infos = {agent: {"collision": env.last_collision} for agent in env.agents}
