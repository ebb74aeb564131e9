"""The numba kernel: the whole `TabularTeam.learn` loop on a topo_nav world.

`run` advances the env and every robot by up to `n_steps` learning steps and stops early at a
logging boundary when asked to (so a Python callback can run between chunks). It mirrors, draw
for draw and float operation for float operation, `TeamNavEnv.step`/`reset` (and the belief
wrapper's `step`/`reset`), the learners of `cql_agents.learners`, `cql_agents.bap` and the
counters of `TabularTeam.learn`. Its arguments are grouped by meaning in the named tuples below
(numba passes them as structs, `state.py` builds them): `Hyper`, `Env`, `Belief`, `Streams`,
`Learners`, `Layout`, `Progress`, `Scratch`.

- the learners' state is one record per state key (the joint state, or with sparse tables its
  number in order of first sight, `Keys`, `numbered`; CQL's and JointActionQ's robots share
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
  (`prefetch`, a hint that never changes a result), and, before the joint action is known,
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
- the functions a step runs (`decide_team`, `_decide`, `_biased_play`, `env_advance`,
  `observe`, `_learn`, `_replay`, ...) are inlined by numba itself (``inline="always"``, at the
  Numba IR level, before LLVM): measured on the maze, CQL +30% CPU steps/s, IndependentQ +50%,
  CentralQ +60%, compiling ~1 s longer; `_replay` as a call (its named tuples flattened into
  ~200 arguments) was 10-15% slower. Small helpers (`take`, `env_uniform`, `_greedy`, ...)
  take the arrays they touch, not the named tuples, and are left to LLVM to inline: every
  numba-level inline site adds compile time;
- with ``Belief.on``, `BeliefStateWrapper`'s sensor and exact filter run after every env step
  and reset (`belief_step`, `belief_reset`): the sensor's own Generator and 1024-draw buffer,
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

import numpy as np
from numba import njit

from cql_agents.fast.arrays import (
    A_COLLISIONS,
    A_COORDINATED,
    A_DECISIONS,
    A_EPISODES,
    A_OPTIMAL,
    A_STEPS,
    A_TIMESTEPS,
    A_TOTAL_EPISODES,
    B_ERROR,
    B_MLS,
    E_COLLISION,
    E_CYCLES,
    E_RESET,
    E_STATE,
    F_COLLISION,
    F_TERMINAL,
    G_CUMULATIVE,
    G_EPISODE_RETURN,
    G_RETURNS,
    NUM_ACC,
    NUM_FACC,
    SPECULATE_NONE,
    bisect_right,
    prefetch_range,
    prefetch_record,
)
from cql_agents.fast.belief_kernel import belief_reset, belief_step
from cql_agents.fast.env_kernel import env_step, env_uniform
from cql_agents.fast.learner_kernel import decide_team, numbered, observe, row_of


# ---------------------------------------------------------------------- the env and the belief
@njit(cache=True, _nrt=False, inline="always")
def env_advance(s, joint, env, belief):
    """`TeamNavEnv.step` of `joint` in `s`, then the belief wrapper's sensing and filtering:
    ``(s2, key2, collision, terminated, reward, ok)``, ``key2`` the learners' next state (the
    filter's most likely state with a belief, else `s2`). ``ok`` is False after a filter
    error, and the env's integer state is then left as it was."""
    s2, flags, reward = env_step(s, joint, env)
    collision = (flags & F_COLLISION) != 0
    terminated = (flags & F_TERMINAL) != 0
    key2 = s2
    if belief.on:
        belief_step(s2, joint, terminated, belief)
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
def env_reset(env, belief):
    """`TeamNavEnv.reset` (no seed) and the belief wrapper's reset after it (which may set the
    filter's error flag)."""
    u = env_uniform(env.rng, env.buf, env.ints, env.block)
    s = np.int64(env.motion.start) if env.factored else bisect_right(env.tables.initial, u)
    ints = env.ints
    ints[E_STATE], ints[E_CYCLES], ints[E_COLLISION], ints[E_RESET] = s, 0, 0, 1
    if belief.on:
        belief_reset(s, belief)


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
    key = bints[B_MLS] if belief.on else numbered(s, hyper, learners, layout)
    while done < n_steps:
        if keys.on and keys.held[0] + 2 > keys.states.shape[0]:
            break  # a step numbers at most two states (the next and a reset's): grow first
        joint = decide_team(
            s, key, True, hyper.speculate, hyper, env, learners, layout, streams, scratch
        )
        acc[A_DECISIONS] += num_robots
        for r in range(num_robots):
            if not learners.explored[r]:
                acc[A_COORDINATED] += 1
        s2, key2, collision, terminated, reward, ok = env_advance(s, joint, env, belief)
        if not ok:
            ints[E_STATE] = s2
            break
        key2 = numbered(key2, hyper, learners, layout)
        # what the next step reads, requested now: key2's record, s2's first outcomes and
        # optimal row
        prefetch_record(q, key2)
        if not env.factored:
            prefetch_range(
                head_cdf, s2 * num_joint * head_cdf.strides[0], num_joint * head_cdf.strides[0]
            )
        if progress.has_optimal:
            prefetch_range(optimal, s2 * num_joint, num_joint)
        truncated = (not terminated) and ints[E_CYCLES] >= env.max_cycles
        if progress.has_optimal and optimal[s, joint]:
            acc[A_OPTIMAL] += 1
        for r in range(learners.distinct):  # (one update of a shared table)
            observe(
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
            env_reset(env, belief)
            s2 = ints[E_STATE]
            key2 = bints[B_MLS] if belief.on else numbered(s2, hyper, learners, layout)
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
            env_reset(env, belief)
            if belief.on and bints[B_ERROR] != 0:
                return e
        total, discounted, discount = 0.0, 0.0, 1.0
        collisions, length, terminated = 0, 0, False
        while True:
            s = ints[E_STATE]
            key = bints[B_MLS] if belief.on else row_of(s, learners.keys)
            joint = decide_team(
                s, key, False, SPECULATE_NONE, hyper, env, learners, layout, streams, scratch
            )
            _, _, collision, terminated, reward, ok = env_advance(s, joint, env, belief)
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
    key = numbered(state, hyper, learners, layout) if insert else row_of(state, learners.keys)
    return decide_team(
        state, key, explore, SPECULATE_NONE, hyper, env, learners, layout, streams, scratch
    )


@njit(cache=True, _nrt=False)
def update(state, joint, rewards, next_state, ended, hyper, learners, layout, streams, scratch):
    """`TabularTeam.observe` of one transition (`state.CompiledTables.update`): both states
    numbered when first seen, then table r's `observe` with ``rewards[r]`` and ``ended[r]``
    (one update of a shared table). The caller leaves room for two rows."""
    key = numbered(state, hyper, learners, layout)
    key2 = numbered(next_state, hyper, learners, layout)
    for r in range(learners.distinct):
        observe(
            r, key, joint, rewards[r], key2, ended[r], hyper, learners, layout, streams, scratch
        )
